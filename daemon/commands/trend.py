"""`acr history SITE --trend`: the site's series as text and a PNG plot (daemon/change_history.py)."""
from __future__ import annotations

import datetime as dt
import math
from pathlib import Path

from acr.daemon.change_history import TrendPoint, plot_trend


def _num(v: float | None, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def trend_lines(reply: dict, site: str, png: str | None) -> list[str]:
    """The table lines; writes the plot and names it on the last line (adds ``trend_png`` to ``reply``)."""
    points = [TrendPoint(p["result_id"], p["started"], p["outcome"],
                         math.nan if p["afd_px"] is None else p["afd_px"], p["motions"],
                         math.nan if p["changed_percent"] is None else p["changed_percent"],
                         math.nan if p["duration_s"] is None else p["duration_s"]) for p in reply.get("trend", [])]
    lines = [f"trend of {site} ({len(points)} inspections):",
             f"  {'date (UTC)':<17} {'outcome':<14} {'AFD px':>7} {'motions':>7} {'changed %':>9} {'duration s':>10}"]
    for p in points:
        when = dt.datetime.fromtimestamp(p.started, dt.timezone.utc).strftime("%Y-%m-%d %H:%M")
        lines.append(f"  {when:<17} {p.outcome:<14} {_num(p.afd_px, '.2f'):>7} {p.motions:>7} "
                     f"{_num(p.changed_percent, '.3f'):>9} {_num(p.duration_s, '.1f'):>10}")
    path = plot_trend(points, site, Path(png or f"{site}-trend.png"))
    reply["trend_png"] = str(path)
    lines.append(f"  plot: {path}")
    return lines
