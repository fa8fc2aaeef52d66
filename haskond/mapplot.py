"""Drawing a radio map report to PNG with matplotlib (the optional ``plot`` extra).

[IO] writes a file. matplotlib is imported on first use only; without it
:func:`render_png` raises :class:`PlotUnavailableError` (the CLI says so and exits 2).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from haskond.errors import HaskondError
from haskond.mapreport import MapReport
from haskond.radiomap import RadioMap

log = logging.getLogger(__name__)


class PlotUnavailableError(HaskondError):
    """matplotlib is not installed (``pip install 'rfkon[plot]'``)."""


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError as err:
        raise PlotUnavailableError(
            "matplotlib is not installed; install the plot extra: pip install 'rfkon[plot]'"
        ) from err
    matplotlib.use("Agg")  # files only: no display needed
    import matplotlib.pyplot as plt

    return plt


def render_png(radio_map: RadioMap, report: MapReport, path: str | Path, *, ap: str) -> None:
    """Draw two panels to ``path`` (PNG): the landmarks (size by samples, cells without
    data shaded) and ``ap``'s mean RSS at every landmark (grey crosses: not heard).

    Raises:
        PlotUnavailableError: no matplotlib. OSError: the file cannot be written.
    """
    plt = _pyplot()
    from matplotlib.patches import Rectangle

    x0, y0, x1, y1 = radio_map.bounds
    pos = radio_map.positions
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 5.5), constrained_layout=True)
    try:
        g = report.grid
        for cx, cy in g.empty:
            left.add_patch(
                Rectangle(
                    (cx - g.cell_x_m / 2, cy - g.cell_y_m / 2),
                    g.cell_x_m,
                    g.cell_y_m,
                    facecolor="#f4c7c3",
                    edgecolor="none",
                )
            )
        samples = report.samples_per_landmark
        sizes = (
            20.0 if samples is None else 8.0 + 60.0 * np.sqrt(np.asarray(samples) / max(samples))
        )
        pts = left.scatter(pos[:, 0], pos[:, 1], s=sizes, c=report.aps_per_landmark, cmap="viridis")
        fig.colorbar(pts, ax=left, label="APs heard")
        left.set_title(
            f"{report.n_landmarks} landmarks, {report.n_aps} APs; "
            f"{len(g.empty)}/{g.nx * g.ny} cells empty (shaded)"
        )
        col = radio_map.ap_index()[ap]
        rss = radio_map.rss[:, col]
        heard = ~np.isnan(rss)
        field = right.scatter(
            pos[heard, 0], pos[heard, 1], c=rss[heard], cmap="plasma", s=60, marker="s"
        )
        right.scatter(pos[~heard, 0], pos[~heard, 1], c="0.6", marker="x", s=20)
        fig.colorbar(field, ax=right, label="mean RSS (dBm)")
        right.set_title(f"AP {ap}: heard at {int(heard.sum())} landmarks")
        for axes in (left, right):
            axes.set_xlim(x0, x1)
            axes.set_ylim(y0, y1)
            axes.set_aspect("equal")
            axes.set_xlabel("x (m)")
            axes.set_ylabel("y (m)")
        fig.savefig(str(path), dpi=100)
    finally:
        plt.close(fig)
    log.info("drew %s", path)
