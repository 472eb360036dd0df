"""The paper's closed-loop campaigns (``evaluate``) and their markdown tables (``report``)."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from .common import _fail

TD_CAMPAIGNS = "td, td-robust, td-modes, model-based"  # the campaigns of a Tokyo Drift model and an instrument


def evaluate(
    name: Annotated[str, typer.Argument(help="campaign: td, td-robust, td-modes, td-single-mode, model-based, 2f2f-vs-rms, "
                                             "2f2f-vs-mask, "
                                             "2f2f-variants, ff-vs-rms, first-step, night")],
    trials: Annotated[Optional[int], typer.Option(help="trials per point (default: the campaign's)")] = None,
    seed: Annotated[int, typer.Option(help="seed of the initial states and the noise")] = 0,
    photons: Annotated[Optional[float], typer.Option(help="photons per frame: adds the preset's detector noise")] = None,
    iterations: Annotated[Optional[int], typer.Option(help="closed-loop iterations per trial (default: the campaign's)")] = None,
    model: Annotated[Optional[str], typer.Option(
        help=f"{TD_CAMPAIGNS}, td-single-mode: TD model directory (the campaign runs its instrument); "
             "several comma-separated: the mean of their estimates (an ensemble)")] = None,
    algorithm: Annotated[Optional[str], typer.Option(
        help="algorithms, comma-separated: td, td-robust, model-based: td,2f2f,model,hybrid; 2f2f-vs-rms: 2f2f,model; "
             "ff-vs-rms: ff,model")] = None,
    higher_order: Annotated[Optional[float], typer.Option(
        help=f"{TD_CAMPAIGNS}: rms (rad) of static higher orders, the 24 Noll modes after the "
             "corrected ones (22-45 for 20 modes)")] = None,
    bandwidth: Annotated[Optional[float], typer.Option(help=f"{TD_CAMPAIGNS}: fractional bandwidth")] = None,
    lyot_shift: Annotated[Optional[float], typer.Option(help=f"{TD_CAMPAIGNS}: Lyot-stop shift, fraction of D")] = None,
    set_: Annotated[Optional[list[str]], typer.Option(
        "--set", help=f"{TD_CAMPAIGNS}, td-single-mode: override an instrument field")] = None,
    render_set: Annotated[Optional[list[str]], typer.Option(
        "--render-set", help=f"{TD_CAMPAIGNS}: render the frames with this field changed, the estimators not told "
                             "(another renderer: pupil_px=256, pupil.supersampling=8)")] = None,
    td_precision: Annotated[Optional[str], typer.Option(
        help=f"{TD_CAMPAIGNS}, td-single-mode: TD's dense layers, fp32 (the export) or int8 (quantised at load; "
             "the files get an -int8 suffix)")] = None,
    td_views: Annotated[Optional[str], typer.Option(
        help=f"{TD_CAMPAIGNS}, td-single-mode: TD's estimate averaged over the instrument's frame symmetries "
             "(group, the default), over the pair and its half turn (half-turn) or of the pair alone (single); the "
             "files get a -half-turn or -single suffix")] = None,
    record: Annotated[bool, typer.Option(help="td, td-robust: record the rows in the model card's metrics")] = False,
    out: Annotated[str, typer.Option(help="folder for the JSON table and the PNG plot")] = "out/evaluation",
    preset: Annotated[Optional[str], typer.Option(help="night: the night preset (keck-l-night, keck-k-night, "
                                                       "scexao-night)")] = None,
    frames: Annotated[Optional[int], typer.Option(help="night: frames in the night")] = None,
    screens: Annotated[Optional[str], typer.Option(help="night: the AO residual screen library (lowfc data "
                                                        "screens)")] = None,
    screens_seed: Annotated[int, typer.Option(help="night: the seed the screen library was made with")] = 0,
    average: Annotated[int, typer.Option(help="night: frames averaged per estimate")] = 1,
    gain: Annotated[float, typer.Option(help="night: the loop gain")] = 0.5,
    model_extra_modes: Annotated[int, typer.Option(
        help="night: Zernike modes after the corrected ones that the model-based fit (and the hybrid's) fits beside "
             "them (0: none; 24 fits Noll 22-45 beside 20 modes)")] = 0,
):
    """Closed-loop campaigns that reproduce the paper's figures (JSON table + PNG plot), and a night."""
    from threadpoolctl import threadpool_limits

    from ..evaluation import run_campaign

    if name == "night":
        if trials is not None or iterations is not None or record or any(
                v is not None for v in (higher_order, bandwidth, lyot_shift, render_set, td_precision, td_views)):
            _fail("night takes --preset, --frames, --screens, --screens-seed, --average, --gain, "
                  "--model-extra-modes, --photons, --algorithm, --model, --set, --seed and --out")
        return _night(out, preset or "keck-l-night", 5000 if frames is None else frames, photons, seed, screens, screens_seed, average,
                      gain, algorithm, model, set_, model_extra_modes)
    if (preset, frames, screens) != (None, None, None) or average != 1 or gain != 0.5 or screens_seed != 0 \
            or model_extra_modes != 0:
        _fail(f"--preset, --frames, --screens, --screens-seed, --average, --gain and --model-extra-modes are the "
              f"night's: campaign {name} does not take them")

    _check_positive(iterations=iterations, photons=photons, higher_order=higher_order, bandwidth=bandwidth,
                    lyot_shift=lyot_shift)
    options = {k: v for k, v in (("iterations", iterations), ("model", model), ("higher_order", higher_order),
                                 ("bandwidth", bandwidth), ("lyot_shift", lyot_shift), ("td_precision", td_precision),
                                 ("td_views", td_views))
               if v is not None}
    _check_td_options(td_precision, td_views, record, model)
    if algorithm is not None:
        options["algorithms"] = tuple(a.strip() for a in algorithm.split(",") if a.strip())
    if set_:
        options["overrides"] = tuple(set_)
    if render_set:
        options["render_overrides"] = tuple(render_set)
    _check_campaign_takes(name, options, record)
    try:
        with threadpool_limits(limits=1, user_api="blas"):  # small matrices: one BLAS thread is fastest
            doc = run_campaign(name, out, trials=trials, seed=seed, photons=photons, **options)
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))
    if record:
        _record_into_card(model, doc)


def _night(out, preset, frames, photons, seed, screens, screens_seed, average, gain, algorithm, model, set_,
           model_extra_modes=0):
    from rich.console import Console

    from threadpoolctl import threadpool_limits

    from ..evaluation.night import Night, night_tables
    from ..progress import ProgressReport

    if photons is not None and photons <= 0:
        _fail(f"--photons must be positive, got {photons}")
    if not 0 < gain <= 1:
        _fail(f"--gain must be in (0, 1], got {gain}")
    if not 1 <= average <= 1000:
        _fail(f"--average must be in 1-1000, got {average}")
    algs = ("td", "model", "hybrid", "2f2f", "ff") if algorithm is None else tuple(
        a.strip() for a in algorithm.split(",") if a.strip())
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            night = Night(out, preset, algs, frames=frames, photons=photons, seed=seed, screens=screens,
                          frames_per_estimate=average, model=model, overrides=tuple(set_ or ()), gain=gain,
                          screens_seed=screens_seed, model_extra_modes=model_extra_modes)
            resumed = f", resumed at frame {night.start}" if night.start else ""
            with ProgressReport(f"night ({preset}{resumed})", frames - night.start, unit="frames") as bar:
                doc = night.run(bar.advance)
    except (ValueError, FileNotFoundError, ImportError) as e:
        _fail(str(e))
    console = Console()
    for table in night_tables(doc):
        console.print(table)
    console.print(f"wrote {out}/night.json and {out}/night.png")


def _check_positive(iterations, photons, higher_order, bandwidth, lyot_shift) -> None:
    if iterations is not None and iterations < 1:
        _fail(f"--iterations must be at least 1, got {iterations}")
    for flag, v in (("--photons", photons), ("--higher-order", higher_order), ("--bandwidth", bandwidth),
                    ("--lyot-shift", lyot_shift)):
        if v is not None and v < 0 or (flag == "--photons" and v is not None and v <= 0):
            _fail(f"{flag} must be positive, got {v}")


def _check_td_options(td_precision, td_views, record, model) -> None:
    """TD's precision and views, and what --record needs: the model card's own float32 graph and group views."""
    from ..estimators.tokyo_drift import PRECISIONS, VIEWS

    if td_precision is not None and td_precision not in PRECISIONS:
        _fail(f"--td-precision must be one of {', '.join(PRECISIONS)}, got {td_precision!r}")
    if td_views is not None and td_views not in VIEWS:
        _fail(f"--td-views must be one of {', '.join(VIEWS)}, got {td_views!r}")
    if record and td_precision not in (None, "fp32"):
        _fail("--record writes the model card's metrics, which are of its float32 graph: run without --td-precision")
    if record and td_views not in (None, "group"):
        _fail("--record writes the model card's metrics, which are of TD's default (group) views: run without --td-views")
    if record and model is not None and "," in model:
        _fail("--record writes one model card's metrics: an ensemble (--model A,B) is not one model")


def _check_campaign_takes(name: str, options: dict, record: bool) -> None:
    """The options given are parameters of the campaign (an unknown campaign is run_campaign's error)."""
    import inspect

    from ..evaluation.campaigns import CAMPAIGNS

    if name in CAMPAIGNS:
        accepted = inspect.signature(CAMPAIGNS[name]).parameters
        for k in options:
            if k not in accepted:
                flag = {"algorithms": "algorithm", "overrides": "set", "render_overrides": "render-set"}.get(
                    k, k).replace("_", "-")
                _fail(f"campaign {name} does not take --{flag}")
    if record and name not in ("td", "td-robust", "model-based"):  # td-modes rows are per mode, not per bin
        _fail("--record writes a Tokyo Drift model card: td, td-robust and model-based only")


def _record_into_card(model: str | None, doc: dict) -> None:
    from pathlib import Path

    from ..evaluation.campaigns import DEFAULT_TD_MODEL
    from ..learning.workflow import campaign_metrics_into_card

    model_dir = model or DEFAULT_TD_MODEL
    campaign_metrics_into_card(model_dir, Path(doc["json_path"]).stem,
                               [r for r in doc["rows"] if r.get("algorithm", "td") == "td"])
    typer.echo(f"recorded in {model_dir}/card.json")


def report(directory: Annotated[str, typer.Argument(help="folder of campaign JSON files")] = "out/evaluation",
           update: Annotated[Optional[str], typer.Option(help="refresh the table blocks of this markdown file")] = None):
    """Print the campaign results of a folder as markdown tables (or refresh a document's tables)."""
    from ..evaluation.report import report as make_report
    from ..evaluation.report import update_markdown

    try:
        if update:
            typer.echo(f"refreshed {update_markdown(update, directory)} table(s) in {update}")
        else:
            typer.echo(make_report(directory))
    except ValueError as e:
        _fail(str(e))
