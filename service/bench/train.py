"""``lowfc bench train``: training throughput of a Tokyo Drift network, in samples per second.

It times the optimiser step that ``lowfc train`` runs (``lowfc.learning.train.training_step``:
forward, magnitude and sign loss, backward, AdamW) on random inputs of a model's shape (its
card's network: frame size, channels, layers), in both memory layouts of the conv tensors,
the default (NCHW) and channels-last (NHWC), which ``lowfc train`` uses, and channels-last with the
forward pass under bfloat16 autocast (``lowfc train --precision bf16``; fast where the CPU has
bfloat16 matrix units, AMX or AVX512-BF16). Best of ``repeats`` runs of ``steps`` steps each, after
one untimed run, the cases taking turns. What a training
run adds (loading the shards, augmentation, validation) is not in it: a card's
``samples_per_s`` is the whole run's.
"""

from __future__ import annotations

from .common import best_time_s, machine_info, set_torch_threads, write_json

__all__ = ["LAYOUTS", "CASES", "run_cases", "run"]

LAYOUTS = ("contiguous", "channels-last")
CASES = (("contiguous", "fp32"), ("channels-last", "fp32"), ("channels-last", "bf16"))  # (layout, precision)


def _network_config(model: str | None):
    from ..learning.network import NetworkConfig

    if model is None:  # the shipped model's shape: 64-px frames and their difference, 20 modes
        return NetworkConfig(frame_shape=(64, 64), num_modes=20, in_channels=3)
    from ..learning.model_dir import load_card

    return NetworkConfig.from_dict(load_card(model).network)


def _case(config, layout: str, precision: str, batch: int, steps: int, seed: int):
    """(one timed run of ``steps`` optimiser steps, the network's parameter count) for a layout and a
    training precision (``train.TRAIN_PRECISIONS``)."""
    import torch

    from ..learning.network import TokyoDriftNet
    from ..learning.train import TrainSettings, training_step

    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; choose from {', '.join(LAYOUTS)}")
    torch.manual_seed(seed)
    net = TokyoDriftNet(config).train()
    channels_last = layout == "channels-last"
    if channels_last:
        net.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    ny, nx = config.frame_shape
    frames = torch.randn(batch, config.in_channels, ny, nx)  # NCHW, as the training batches come
    act, target = torch.randn(batch, config.num_modes), torch.randn(batch, config.num_modes) * 0.3
    settings = TrainSettings(batch_size=batch, precision=precision)

    def run_steps():
        for _ in range(steps):
            training_step(net, opt, frames, act, target, settings, channels_last)

    return run_steps, net.num_parameters()


def run_cases(config, cases=CASES, *, batch: int = 256, steps: int = 10, repeats: int = 3,
              seed: int = 0, progress=None) -> list[dict]:
    """Time every (layout, precision) case, the cases taking turns in each repeat (a shared
    machine's drift hits them alike); best of ``repeats`` after one untimed run each.
    ``progress()`` is called after each of the (repeats + 1) x cases runs."""
    if batch < 1 or steps < 1 or repeats < 1:
        raise ValueError(f"batch, steps and repeats must be >= 1, got {batch}, {steps} and {repeats}")
    runs = {case: _case(config, *case, batch, steps, seed) for case in cases}
    best = {case: float("inf") for case in cases}
    tick = progress or (lambda: None)
    for fn, _ in runs.values():
        fn()
        tick()
    for _ in range(repeats):
        for case, (fn, _) in runs.items():
            best[case] = min(best[case], best_time_s(fn, 1, warmup=0))
            tick()
    return [{"layout": layout, "precision": precision, "batch": batch, "steps": steps,
             "parameters": runs[(layout, precision)][1],
             "samples_per_s": batch * steps / best[(layout, precision)],
             "ms_per_step": 1e3 * best[(layout, precision)] / steps}
            for layout, precision in cases]


def run(json_path: str | None = None, *, model: str | None = None, batch: int = 256, steps: int = 10,
        repeats: int = 3, torch_threads: int | None = None, console=None) -> dict:
    from rich.console import Console

    from ..progress import ProgressReport
    from ..tables import fitted_table

    console = console or Console()
    threads = set_torch_threads(torch_threads)
    config = _network_config(model)
    with ProgressReport("bench train", (repeats + 1) * len(CASES), unit="runs", announce=False) as bar:
        bar.case(", ".join(f"{layout} {precision}" for layout, precision in CASES) + ", in turns")
        cases = run_cases(config, batch=batch, steps=steps, repeats=repeats, progress=bar.advance)
    base = cases[0]["samples_per_s"]
    for c in cases:
        c["speedup"] = c["samples_per_s"] / base
    result = {
        "benchmark": "train",
        "settings": {"model": model, "network": config.to_dict(),
                     "parameters": cases[0]["parameters"], "batch": batch, "steps": steps,
                     "repeats": repeats, "torch_threads": threads, "timing": "best of repeats",
                     "optimiser": "AdamW", "inputs": "random"},
        "machine": machine_info(),
        "cases": cases,
    }
    cells = [[c["layout"], c["precision"], f"{c['samples_per_s']:.0f}", f"{c['ms_per_step']:.1f}", f"{c['speedup']:.2f}x"]
             for c in cases]
    console.print(fitted_table(f"lowfc bench train: {result['settings']['parameters']:,} parameters, batch {batch}, "
                               f"torch {threads} thread(s)", ["layout", "precision", "samples/s", "ms per step",
                                                              "speed-up"], cells, left=(0, 1)))
    write_json(result, json_path, console)
    return result
