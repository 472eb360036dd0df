"""``lowfc render``: render an instrument with an injected aberration to a PNG.

The optical model end to end: the camera frame of the aberrated instrument, the
coronagraphic image of the perfectly corrected one and the unocculted PSF, saved as one PNG,
with the Strehl ratio and the raw contrast printed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .files import instrument_from_spec
from .optics.zernike import modal_rms_rad

__all__ = ["run_render"]


def run_render(preset: str = "keck-nirc2-k", overrides: list[str] | None = None, rms_rad: float = 0.3, seed: int = 1,
             out: str | Path = "lowfc-render.png", console=None) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    inst = instrument_from_spec(preset, overrides, seed=seed)
    cfg = inst.config
    rng = np.random.default_rng(seed)
    aberration = inst.random_aberration(rms_rad, rng)
    inst.set_aberration(aberration)
    inst.apply_dm(np.zeros(inst.num_modes))
    frame = inst.frame()
    figures = {
        "injected_rms_rad": float(modal_rms_rad(aberration)),
        "strehl_aberrated": inst.strehl(),
        "raw_contrast_aberrated": inst.raw_contrast(),
        "strehl_corrected": inst.strehl(-aberration),
        "raw_contrast_corrected": inst.raw_contrast(-aberration),
    }
    corrected = inst.image(-aberration)
    unocculted = inst.image(coronagraph=False)

    extent_lod = np.array([-1, 1, -1, 1]) * cfg.detector.num_px / (2 * cfg.px_per_lod)
    fig, axes = plt.subplots(1, 3, figsize=(13.5, 4.4), constrained_layout=True)
    floor = 1e-7
    panels = [
        (frame.astype(np.float64), f"camera frame ({cfg.detector.dtype}, ADU)\n{rms_rad:.2f} rad rms injected", None),
        (np.maximum(corrected / inst.unocculted_peak, floor), "perfectly corrected\n(contrast to unocculted peak)", floor),
        (np.maximum(unocculted / inst.unocculted_peak, floor), "unocculted PSF, aberrated\n(normalised peak)", floor),
    ]
    for ax, (img, title, vmin) in zip(axes, panels):
        lo = vmin if vmin is not None else max(float(img[img > 0].min()) if np.any(img > 0) else 1.0, 1.0)
        im = ax.imshow(np.maximum(img, lo), origin="lower", extent=extent_lod, norm=LogNorm(vmin=lo, vmax=img.max()),
                       cmap="inferno")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(r"x ($\lambda_0/D$)")
        ax.set_ylabel(r"y ($\lambda_0/D$)")
        fig.colorbar(im, ax=ax, shrink=0.85)
    fig.suptitle(f"lowfc render: {cfg.name}, {cfg.coronagraph.kind} coronagraph, {cfg.band.name} "
                 f"({cfg.wavelength_um:.3f} um), {inst.num_modes} Zernike modes", fontsize=11)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)

    table = Table(title=f"{cfg.name}: {cfg.description}")
    table.add_column("quantity")
    table.add_column("aberrated", justify="right")
    table.add_column("corrected", justify="right")
    table.add_row("residual rms (rad)", f"{figures['injected_rms_rad']:.3f}", "0.000")
    table.add_row("Strehl ratio (on-axis)", f"{figures['strehl_aberrated']:.3f}", f"{figures['strehl_corrected']:.3f}")
    table.add_row("raw contrast, 3-8 lambda/D", f"{figures['raw_contrast_aberrated']:.2e}",
                  f"{figures['raw_contrast_corrected']:.2e}")
    console.print(table)
    console.print(f"lambda_0/D = {cfg.lod_mas:.1f} mas, {cfg.px_per_lod:.2f} px per lambda_0/D, "
                  f"{cfg.detector.photons_per_frame:.1e} photons per frame")
    console.print(f"wrote {out}")
    return {"png": str(out), **figures}
