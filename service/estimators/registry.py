"""The one list of the wavefront estimators: what each is, where it applies, what it needs, how it is built.

The control plane's accepted names and checks, the daemon's build, the command line's choices, the
benchmarks and the campaigns all read it: a new estimator is its module plus one ``register`` call
below (or in a user's own code, before the service is built).

Pure: no I/O (the estimators layer's import contract).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

from .base import Estimator

__all__ = ["EstimatorSpec", "at_start", "make_estimator", "names", "on_request", "register", "selectable", "spec",
           "suggest", "unregister"]


@dataclass(frozen=True)
class EstimatorSpec:
    """One estimator as the service offers it.

    Attributes
    ----------
    name : str
        Its name in ``PUT /estimator``, ``LOWFC_ALGORITHM``, the campaigns and the benches.
    description : str
    coronagraphs : tuple of str or None
        The coronagraph kinds (``InstrumentConfig.coronagraph.kind``) it applies to; None: any.
    needs_td_model : bool
        It runs a trained Tokyo Drift model (loaded from a model directory).
    build : callable or None
        ``build(instrument, td=None, **options) -> Estimator``; None for Tokyo Drift itself, which is
        loaded from its model directory.
    on_request : bool
        Built when first selected (seconds: the model-based fit's operator), not when the loop starts.
    """

    name: str
    description: str
    coronagraphs: tuple[str, ...] | None = None
    needs_td_model: bool = False
    build: Callable[..., Estimator] | None = None
    on_request: bool = False

    def applies_to(self, coronagraph: str) -> bool:
        return self.coronagraphs is None or coronagraph in self.coronagraphs


_REGISTRY: dict[str, EstimatorSpec] = {}


def register(entry: EstimatorSpec, replace: bool = False) -> EstimatorSpec:
    """Add an estimator (refused, ValueError, where the name is taken and ``replace`` is false)."""
    if not entry.name or not entry.name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"an estimator's name is letters, digits, '-' and '_', got {entry.name!r}")
    if entry.name in _REGISTRY and not replace:
        raise ValueError(f"an estimator named {entry.name!r} is registered already")
    if entry.build is None and not entry.needs_td_model:
        raise ValueError(f"estimator {entry.name!r}: give build(instrument, td=None, **options)")
    _REGISTRY[entry.name] = entry
    return entry


def unregister(name: str) -> None:
    _REGISTRY.pop(name, None)


def names() -> tuple[str, ...]:
    """Every registered estimator's name, in registration order."""
    return tuple(_REGISTRY)


def spec(name: str) -> EstimatorSpec:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; one of {', '.join(_REGISTRY)}") from None


def at_start(coronagraph: str) -> list[str]:
    """The estimators a loop on this coronagraph builds when it starts: no model, not on request."""
    return [s.name for s in _REGISTRY.values()
            if s.build is not None and not s.needs_td_model and not s.on_request and s.applies_to(coronagraph)]


def on_request() -> tuple[str, ...]:
    """The estimators built when first selected."""
    return tuple(s.name for s in _REGISTRY.values() if s.on_request)


def selectable(installed: Iterable[str], coronagraph: str) -> list[str]:
    """What ``PUT /estimator`` accepts now: the installed estimators, and those built on request whose
    needs are met (a Tokyo Drift model loaded, for those that need one)."""
    have = set(installed)
    extra = {s.name for s in _REGISTRY.values() if s.on_request and s.applies_to(coronagraph)
             and (not s.needs_td_model or "td" in have)}
    return sorted(have | extra)


def suggest(coronagraph: str, but: str | None = None) -> str:
    """The estimators that apply to a coronagraph, for a refusal to name: those that need no training
    first (``model``), e.g. "model (no training), td (a trained model), hybrid (a trained model)"."""
    specs = sorted((s for s in _REGISTRY.values() if s.applies_to(coronagraph) and s.name != but),
                   key=lambda s: (s.needs_td_model, s.on_request, s.name))
    return ", ".join(f"{s.name} ({'a trained model' if s.needs_td_model else 'no training'})" for s in specs)


def make_estimator(name: str, instrument, td: Estimator | None = None, **options) -> Estimator:
    """Build a registered estimator for an instrument (``td``: the loaded Tokyo Drift estimator, for those
    that need one); options go to its builder."""
    s = spec(name)
    if s.build is None:
        raise ValueError(f"{name!r} is loaded from a model directory (LOWFC_MODEL, POST /models/load), not built")
    if s.needs_td_model and td is None:
        raise ValueError(f"{name!r} needs a Tokyo Drift model: load one first")
    return s.build(instrument, td=td, **options)  # an estimator refuses an instrument it is not for, saying why


def _ff(instrument, td=None, **options):
    from .fast_furious import FastAndFurious

    return FastAndFurious.from_instrument(instrument, **options)


def _two_fast(instrument, td=None, **options):
    from .two_fast import TwoFastTwoFurious

    return TwoFastTwoFurious.from_instrument(instrument, **options)


def _model(instrument, td=None, **options):
    from .model_based import ModelBased

    return ModelBased.from_instrument(instrument, **options)


def _hybrid(instrument, td=None, model_based=None, switch_rms_rad: float = 1.0, **options):
    """TD then the model-based fit; ``model_based``: one built already (the service shares its ``model``)."""
    from .hybrid import Hybrid

    return Hybrid(td, model_based if model_based is not None else _model(instrument, **options), switch_rms_rad)


register(EstimatorSpec("ff", "classic Fast and Furious: the pointwise solve of the odd and even fields",
                       coronagraphs=("none",), build=_ff))
register(EstimatorSpec("2f2f", "2 Fast 2 Furious: F&F's equations through a symmetric amplitude coronagraph",
                       coronagraphs=("none", "lyot"), build=_two_fast))
register(EstimatorSpec("td", "Tokyo Drift: a trained network over the two frames and the DM change",
                       needs_td_model=True))
register(EstimatorSpec("model", "the model-based fit of both frames through the instrument's optical model",
                       build=_model, on_request=True))
register(EstimatorSpec("hybrid", "Tokyo Drift while the residual is large, then the model-based fit",
                       needs_td_model=True, build=_hybrid, on_request=True))
