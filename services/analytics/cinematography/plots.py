"""The episode's plots as PNG bytes (matplotlib's object API on the Agg canvas: no pyplot state)."""

from __future__ import annotations

import io

import numpy as np

from shared.contracts.analytics import AnalyticsFile
from shared.geometry.conventions import floor_axes

PLOT_NAMES = ("fov_histogram", "cameras_topdown", "people_heatmap", "screen_time", "shot_lengths")


def _figure(width: float = 6.0, height: float = 4.0):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    fig.subplots_adjust(left=0.14, right=0.95, bottom=0.12, top=0.92)  # fixed margins: no layout pass per figure
    return fig, fig.add_subplot(1, 1, 1)


def _png(fig) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def plots(doc: AnalyticsFile) -> dict[str, bytes]:
    """Plot name (PLOT_NAMES) -> PNG."""
    ep = doc.episode
    unit = "m" if doc.units == "m" else "world units"
    out: dict[str, bytes] = {}

    fig, ax = _figure()
    edges = np.asarray(ep.fov_histogram.edges)
    ax.bar(edges[:-1], ep.fov_histogram.counts, width=np.diff(edges), align="edge", edgecolor="k")
    ax.set(xlabel="horizontal field of view (deg)", ylabel="frames", title="Field of view")
    out["fov_histogram"] = _png(fig)

    e1, e2 = floor_axes(np.asarray(doc.up))
    fig, ax = _figure(6, 6)
    if ep.cameras:
        pos = np.array([c.position for c in ep.cameras])
        fwd = np.array([c.forward for c in ep.cameras])
        xy, d = np.c_[pos @ e1, pos @ e2], np.c_[fwd @ e1, fwd @ e2]
        span = float(np.ptp(xy, axis=0).max()) or 1.0
        shots = sorted({str(c.shot) for c in ep.cameras})
        colours = [shots.index(str(c.shot)) for c in ep.cameras]
        ax.quiver(xy[:, 0], xy[:, 1], d[:, 0], d[:, 1], colours, cmap="tab10", angles="xy", scale_units="xy",
                  scale=4.0 / span)
    if ep.people_floor_points:
        p = np.asarray(ep.people_floor_points)
        ax.scatter(p[:, 0], p[:, 1], s=6, c="0.4", label="people (pelvis)")
        ax.legend(loc="best")
    ax.set(xlabel=unit, ylabel=unit, title="Cameras from above (colour: shot)", aspect="equal")
    out["cameras_topdown"] = _png(fig)

    fig, ax = _figure(6, 6)
    if ep.people_floor_points:
        p = np.asarray(ep.people_floor_points)
        centre, half = (p.max(0) + p.min(0)) / 2, max(float(np.ptp(p, axis=0).max()) / 2 * 1.1, 0.5)
        counts, xe, ye = np.histogram2d(p[:, 0], p[:, 1], bins=24, range=[(c - half, c + half) for c in centre])
        image = ax.imshow(counts.T, origin="lower", extent=(xe[0], xe[-1], ye[0], ye[-1]), cmap="magma")
        fig.colorbar(image, ax=ax, label="person-frames")
    ax.set(xlabel=unit, ylabel=unit, title="Where people stand (from above)")
    out["people_heatmap"] = _png(fig)

    fig, ax = _figure()
    tracks = [str(t.track_id) for t in ep.screen_time]
    timed = all(t.seconds is not None for t in ep.screen_time)
    ax.bar(tracks, [t.seconds if timed else t.frames for t in ep.screen_time])
    ax.set(xlabel="track", ylabel="seconds" if timed else "frames", title="Screen time per person")
    out["screen_time"] = _png(fig)

    fig, ax = _figure()
    lengths = [s.seconds if ep.shot_lengths.unit == "s" else s.frames for s in doc.shots]
    ax.hist(lengths, bins=max(1, min(20, len(lengths))), edgecolor="k")
    ax.set(xlabel="shot length (s)" if ep.shot_lengths.unit == "s" else "shot length (frames)", ylabel="shots",
           title="Shot lengths")
    out["shot_lengths"] = _png(fig)
    return out
