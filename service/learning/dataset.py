"""Training data on disk: a directory of shards, each seeded by its index.

``<dir>/dataset.json`` holds the instrument configuration, the recipe, the base seed and the
shard size; ``<dir>/shard-00000.npz`` ... hold the samples (``recipe.SampleBatch`` arrays).
Shard k is drawn with seed (base seed, k): any shard can be made alone, in any process, in any
order (N local processes or a cluster job array writing to one directory), and a run is
reproducible. ``generate`` writes a shard to a temporary name and renames it, so a shard file is
either whole or absent, and shards already present are skipped: an interrupted run resumes.
The wall time of a run of ``workflow.make_dataset`` (one host, N processes) is added to
dataset.json (what a model card reports as the cost of its data); slices made as separate jobs
(``lowfc data generate --shards``) do not record theirs, so that concurrent jobs never write the
same file.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
import time
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .recipe import DataRecipe, Generator

__all__ = ["DatasetSpec", "LoopPolicy", "generate", "generate_shard", "load_arrays", "read_shards", "shard_indices",
           "shard_path", "read_spec"]

SPEC_FILE = "dataset.json"


class LoopPolicy(BaseModel):
    """On-policy data (``Generator.closed_loop_sample``): the model whose closed loops make the
    pairs, the loop steps per initial error and the range of the loop gain."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    model: str = Field(description="model directory steering the loops")
    weights_sha256: str = Field(description="its weights (the data depends on them)")
    steps: int = Field(10, ge=1, le=100, description="pairs per loop")
    gain_range: tuple[float, float] = Field((0.2, 1.0), description="uniform range of the loop gain")

    @model_validator(mode="after")
    def _check(self):
        lo, hi = self.gain_range
        if not 0 < lo <= hi <= 1:
            raise ValueError(f"gain_range: 0 < low <= high <= 1, got ({lo}, {hi})")
        return self

    @classmethod
    def of_model(cls, directory, **kw) -> "LoopPolicy":
        from .model_dir import WEIGHTS, ModelDirectoryError, load_card

        sha = load_card(directory).file_sha256(WEIGHTS)
        if sha is None:
            raise ModelDirectoryError(f"{directory}: the card gives no sha256 for {WEIGHTS}")
        return cls(model=str(directory), weights_sha256=sha, **kw)

    def load(self, instrument):
        """The policy function of ``closed_loop_sample``: the model's torch network (its weights
        checked against ``weights_sha256``) on the instrument it must match."""
        import torch

        from .model_dir import WEIGHTS, ModelDirectoryError, check_matches, load_network
        from ..estimators.td_inference import pair_estimate

        card, net = load_network(self.model)
        if card.file_sha256(WEIGHTS) != self.weights_sha256:
            raise ModelDirectoryError(f"{self.model} is not the model this dataset was made with (its weights "
                                      f"changed): make the data with it again, in another directory")
        check_matches(card, instrument)
        norm = card.input_normalisation()

        group = card.flip_group()

        @torch.no_grad()
        def run(x, a):
            return tuple(t.numpy() for t in net(torch.from_numpy(x), torch.from_numpy(a)))

        def policy(current, previous, change):
            x = norm.inputs(current.numpy(), previous.numpy())
            return pair_estimate(run, x, np.asarray(change), norm.actuation_scale_rad, group)[0]

        return policy


class DatasetSpec:
    """What a dataset directory is made of: random pairs of the recipe, or with a ``policy`` the
    pairs of closed loops that a model steers over the recipe's instruments."""

    def __init__(self, instrument_config, recipe: DataRecipe, seed: int, shard_size: int, num_shards: int,
                 policy: LoopPolicy | None = None):
        self.instrument_config, self.recipe = instrument_config, recipe
        self.seed, self.shard_size, self.num_shards = int(seed), int(shard_size), int(num_shards)
        self.policy = policy
        if policy is not None and self.shard_size % policy.steps:
            raise ValueError(f"a shard of on-policy data holds whole loops: shard_size {self.shard_size} is not a "
                             f"multiple of the {policy.steps} steps per loop")

    def to_dict(self) -> dict:
        d = {"instrument": self.instrument_config.model_dump(mode="json"), "recipe": self.recipe.model_dump(mode="json"),
             "seed": self.seed, "shard_size": self.shard_size, "num_shards": self.num_shards,
             "layout": "log_contrast (N, 2, ny, nx) float16: channel 0 current frame, 1 previous; "
                       "actuation_rad = DM change previous -> current; target_rad = current error"}
        if self.policy is not None:
            d["policy"] = self.policy.model_dump(mode="json")
        return d

    def identity(self) -> str:
        """sha256 of what determines the data (instrument, recipe, seed, shards, the policy's weight hash,
        not where its model lay): the cost of a model's lineage counts each dataset's generation once by it."""
        import hashlib

        d = self.to_dict()
        if "policy" in d:
            d["policy"] = {k: v for k, v in d["policy"].items() if k != "model"}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    @classmethod
    def from_dict(cls, d: dict) -> "DatasetSpec":
        from ..optics.presets import InstrumentConfig, legacy_instrument_doc

        policy = None if d.get("policy") is None else LoopPolicy.model_validate(d["policy"])
        # data written before the renderer's fields was rendered by the renderer of then
        return cls(InstrumentConfig.model_validate(legacy_instrument_doc(d["instrument"])),
                   DataRecipe.model_validate(d["recipe"]),
                   d["seed"], d["shard_size"], d["num_shards"], policy)


def shard_path(directory, k: int) -> Path:
    return Path(directory) / f"shard-{k:05d}.npz"


def read_spec(directory) -> DatasetSpec:
    p = Path(directory) / SPEC_FILE
    if not p.exists():
        raise FileNotFoundError(f"{directory} is not a dataset directory: {SPEC_FILE} is missing")
    return DatasetSpec.from_dict(json.loads(p.read_text()))


def write_spec(directory, spec: DatasetSpec) -> None:
    """Write dataset.json, or check that the one there describes the same data."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    p = d / SPEC_FILE
    doc = spec.to_dict()
    if p.exists():
        old = json.loads(p.read_text())
        # Read back through the models: a field added since, at its default, is the same data.
        known = DatasetSpec.from_dict(old).to_dict()
        for k in ("instrument", "recipe", "seed", "shard_size", "policy"):
            if known.get(k) != doc.get(k):
                raise ValueError(f"{directory} already holds a dataset with a different {k}; choose another directory")
        if int(old.get("num_shards", 0)) >= spec.num_shards:
            return  # the same data, as large or larger: nothing to write
        doc["num_shards"] = spec.num_shards
    _atomic_write(p, json.dumps(doc, indent=1).encode())


def record_generation(directory, seconds: float, shards: int) -> dict:
    """Add the wall time spent making shards to dataset.json (what a model card reports as the
    cost of its data, whichever run made them); returns the totals."""
    p = Path(directory) / SPEC_FILE
    doc = json.loads(p.read_text())
    g = doc.setdefault("generation", {"seconds": 0.0, "shards": 0})
    g["seconds"] = float(g["seconds"]) + float(seconds)
    g["shards"] = int(g["shards"]) + int(shards)
    _atomic_write(p, json.dumps(doc, indent=1).encode())
    return g


def generation_record(directory) -> dict:
    return json.loads((Path(directory) / SPEC_FILE).read_text()).get("generation", {"seconds": 0.0, "shards": 0})


def _atomic_write(path: Path, data: bytes) -> None:
    """Write under a unique temporary name in the same directory, then rename: whole or absent,
    whatever other processes write beside it."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".part")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def make_generator(spec: DatasetSpec) -> Generator:
    """The spec's generator; with a policy, its loaded policy function as ``gen.policy``."""
    from ..optics.instrument import Instrument

    gen = Generator(Instrument(spec.instrument_config, seed=0), spec.recipe)
    if spec.policy is not None:
        gen.policy = spec.policy.load(gen.instrument)
    return gen


def generate_shard(spec: DatasetSpec, k: int, generator: Generator | None = None) -> dict:
    """Draw shard k (numpy arrays) with seed (spec.seed, k)."""
    gen = generator or make_generator(spec)
    rng = np.random.default_rng([spec.seed, k])
    if spec.policy is None:
        return gen.sample(spec.shard_size, rng).arrays()
    p = spec.policy
    policy = gen.policy or p.load(gen.instrument)
    return gen.closed_loop_sample(spec.shard_size // p.steps, p.steps, policy, p.gain_range, rng).arrays()


def _write_shard(directory, k: int, arrays: dict) -> None:
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    _atomic_write(shard_path(directory, k), buf.getvalue())


def generate(directory, spec: DatasetSpec, shards=None, progress=None, write_dataset_file: bool = True) -> dict:
    """Make the shards (default: all) that are not on disk yet; returns timing figures.

    ``write_dataset_file=False`` for workers of a run that wrote (and checked) dataset.json first.
    """
    if write_dataset_file:
        write_spec(directory, spec)
    todo = [k for k in (range(spec.num_shards) if shards is None else shards) if not shard_path(directory, k).exists()]
    gen = make_generator(spec) if todo else None
    t0 = time.perf_counter()
    for k in todo:
        _write_shard(directory, k, generate_shard(spec, k, gen))
        if progress is not None:
            progress(k)
    dt = time.perf_counter() - t0
    return {"shards_made": len(todo), "seconds": dt, "pairs_per_s": len(todo) * spec.shard_size / dt if todo else 0.0}


@dataclass(frozen=True)
class _Member:
    """Where one array of a shard (an ``np.savez`` zip, members stored uncompressed) lies in its file."""

    data_offset: int
    header: bytes  # the .npy header, which the member's CRC covers with the data
    dtype: np.dtype
    shape: tuple
    crc: int


def _shard_members(path: Path, keys) -> dict[str, _Member] | None:
    """The named arrays' places in a shard, or None when one is not a stored C-order member (then
    ``np.load`` reads it). A missing array is a KeyError naming it."""
    with zipfile.ZipFile(path) as zf, open(path, "rb") as f:
        out = {}
        for name in keys:
            try:
                info = zf.getinfo(name + ".npy")
            except KeyError:
                raise KeyError(f"{path} holds no array {name!r} (it has {', '.join(zf.namelist())})") from None
            if info.compress_type != zipfile.ZIP_STORED:
                return None
            f.seek(info.header_offset)
            local = f.read(30)
            if local[:4] != b"PK\x03\x04":
                raise ValueError(f"{path} is damaged: no zip entry where {name} should begin")
            start = info.header_offset + 30 + sum(struct.unpack("<HH", local[26:30]))
            f.seek(start)
            version = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read_header(f)
            if fortran or dtype.hasobject:
                return None
            end = f.tell()
            f.seek(start)
            out[name] = _Member(end, f.read(end - start), dtype, tuple(shape), info.CRC)
    return out


def _read_member(path: Path, m: _Member, out: np.ndarray) -> None:
    """One array of a shard straight into ``out`` (C-contiguous, its shape and dtype), CRC checked."""
    buf = memoryview(out).cast("B")
    with open(path, "rb") as f:
        f.seek(m.data_offset)
        got = f.readinto(buf)
    if got != buf.nbytes:
        raise ValueError(f"{path} is truncated: {got} of the {buf.nbytes} bytes of an array")
    if zlib.crc32(buf, zlib.crc32(m.header)) != m.crc:
        raise ValueError(f"{path} is damaged: an array fails its CRC check; make the shard again")


def read_shards(paths, keys=("log_contrast", "actuation_rad", "target_rad")) -> dict:
    """The named arrays of shard files, concatenated along the samples.

    Each array is read straight from its file into its place in the result, its CRC checked: no
    intermediate copy, so loading needs the result's memory only (a compressed shard, which np.savez
    does not write, goes through ``np.load``). ``np.load`` of every shard and a concatenation, as
    before, is slower and needs twice the memory: ``lowfc bench data`` times both.
    """
    paths = [Path(p) for p in paths]
    members = [_shard_members(p, keys) for p in paths]
    loaded = [None if m is not None else _np_load(p, keys) for p, m in zip(paths, members)]
    out = {}
    for name in keys:
        parts = [(m[name].shape, m[name].dtype) if m is not None else (a[name].shape, a[name].dtype)
                 for m, a in zip(members, loaded)]
        rest, dtype = parts[0][0][1:], parts[0][1]
        for p, (shape, dt) in zip(paths, parts):
            if shape[1:] != rest or dt != dtype:
                raise ValueError(f"{p}: {name} is {dt}{list(shape)}, the first shard's {dtype}{[None, *rest]}")
        res = np.empty((sum(shape[0] for shape, _ in parts),) + rest, dtype=dtype)
        i = 0
        for p, m, a, (shape, _) in zip(paths, members, loaded, parts):
            if m is not None:
                _read_member(p, m[name], res[i:i + shape[0]])
            else:
                res[i:i + shape[0]] = a[name]
            i += shape[0]
        out[name] = res
    return out


def _np_load(path: Path, keys) -> dict:
    with np.load(path) as z:
        return {name: z[name] for name in keys}


def shard_indices(directory, shards=None) -> list[int]:
    """The shards to read: those given, or all present, in order (none present is refused)."""
    spec = read_spec(directory)
    ks = [k for k in range(spec.num_shards) if shard_path(directory, k).exists()] if shards is None else list(shards)
    if not ks:
        raise FileNotFoundError(f"{directory} holds no shard yet: run lowfc data generate")
    return ks


def load_arrays(directory, shards=None, keys=("log_contrast", "actuation_rad", "target_rad")) -> dict:
    """Concatenate arrays of the shards on disk (default: all present, in order)."""
    return read_shards([shard_path(directory, k) for k in shard_indices(directory, shards)], keys)
