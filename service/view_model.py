"""What the live view shows: the service's output messages (and the simulator's truth) turned
into Rerun entities. Pure: no zenoh, no files, no clock; ``bslam view`` (service/view.py) feeds
it decoded messages and logs what it returns. Needs the ``view`` extra (rerun-sdk).

Everything is on the timeline ``t``, the service's data clock (docs/protocol.md), so a recording
can be scrubbed in data time. Entity paths:

- ``map/estimate/{trajectory,vehicle,heading,ellipse}``: the estimated path, the current pose
  and its 3-sigma position ellipse;
- ``map/landmarks/{points,ellipses}``: mapped landmarks (labelled with their ids), 3 sigma;
- ``map/initializing``: candidates still initializing, at their best pair's estimate;
- ``map/camera/{fov,fused,gated,initializer}``: the camera's field of view at its pan, and the
  current frame's bearings as rays coloured by what became of them;
- ``map/truth/{trajectory,vehicle,landmarks}``: the simulator's truth, when it is published;
- ``plots/...``: NIS, position sigma (and the error against truth), loop rate, deadline
  misses, landmark counts; ``log/status``: status changes with their flags.
"""
from __future__ import annotations

import bisect
import math
import warnings
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

# rerun-sdk 0.39 warns on every import under Python 3.10 (the floor here): once is in the docs.
warnings.filterwarnings("ignore", message="Python 3.10 reaches end-of-life", category=DeprecationWarning)
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

#: Colours (RGB) of the rays by fate, and of the other layers.
FATE_COLOURS = {"fused": (40, 200, 80), "gated": (230, 50, 50), "initializer": (250, 190, 30)}
ESTIMATE = (70, 140, 255)
LANDMARK = (255, 120, 40)
CANDIDATE = (250, 190, 30)
TRUTH = (170, 170, 170)
CAMERA = (120, 200, 230)
#: Kinds of status record that are bearings of the current frame (``stored`` rows are past
#: sightings fused when a landmark is initialized; they get no ray).
CURRENT_KINDS = ("landmark", "inverse-depth", "initializer")
#: Default camera drawn when the simulator does not say: its default field of view and range.
DEFAULT_FOV = math.radians(120.0)
DEFAULT_RANGE = 30.0
_EPS = 1e-6  # s: stamps a step apart are, whatever their rounding
_CIRCLE = np.linspace(0.0, 2.0 * math.pi, 37)


@dataclass(frozen=True)
class Log:
    """One thing to log: ``path``, the archetype, and the data time (None: static)."""

    path: str
    item: Any
    t: float | None


def _list(m: Any, key: str) -> list:
    """A message's list field, or an empty list when it is missing or not a list (a message
    from another version, or a broken one, draws what it can and never raises)."""
    v = m.get(key)
    return v if isinstance(v, list) else []


def _ui(points: float) -> float:
    """A radius in UI points (constant on screen at any zoom): rerun's negative radius."""
    return -float(points)


def ellipse(cx: float, cy: float, sxx: float, sxy: float, syy: float, k: float = 3.0) -> np.ndarray:
    """The k-sigma ellipse of a 2-D Gaussian as a closed polygon (37, 2)."""
    w, V = np.linalg.eigh(np.array([[sxx, sxy], [sxy, syy]], dtype=float))
    pts = V @ (k * np.sqrt(np.maximum(w, 0.0))[:, None] * np.vstack([np.cos(_CIRCLE), np.sin(_CIRCLE)]))
    return pts.T + (cx, cy)


def fate(kind: str, fused: bool) -> str:
    if fused:
        return "fused"
    return "initializer" if kind == "initializer" else "gated"


def _finite(*v) -> bool:
    return all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)


class ViewModel:
    """Turns messages into ``Log`` items; keeps only what it needs to draw the history
    (the trajectories, decimated) and the latest pose (for the camera's rays)."""

    def __init__(self, trail_step: float = 0.1, trail_points: int = 10):
        self.trail_step = trail_step  # s of data time between two points of a drawn path, at least
        self.trail_points = trail_points  # new points between two re-logs of a path
        self.fov, self.max_range = DEFAULT_FOV, DEFAULT_RANGE
        self.pose: tuple[float, float, float] | None = None  # x, y, psi of the latest state
        self.truth: deque[tuple[float, float, float]] = deque(maxlen=200)  # recent (t, x, y)
        self._paths = {"estimate": _Path(), "truth": _Path()}
        self._status: tuple | None = None
        self._diag_prev: tuple[float, float] | None = None  # wall arrival, ticks
        self.counts = {"state": 0, "map": 0, "status": 0, "diagnostics": 0, "truth": 0, "truth_map": 0}

    def truth_at(self, t: float, slack: float = 0.2):
        """The true position at ``t``, interpolated between the truth messages around it
        (None when none is within ``slack`` s)."""
        if not self.truth or t < self.truth[0][0] - slack or t > self.truth[-1][0] + slack:
            return None
        ts = [p[0] for p in self.truth]
        i = bisect.bisect_left(ts, t)
        if i == 0 or i == len(ts):
            p = self.truth[min(i, len(ts) - 1)]
            return p[1], p[2]
        (t0, x0, y0), (t1, x1, y1) = self.truth[i - 1], self.truth[i]
        w = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
        return x0 + w * (x1 - x0), y0 + w * (y1 - y0)

    # --- static ----------------------------------------------------------------------------
    def static(self) -> list[Log]:
        """Once at the start: the map frame (x right, y up: the 2-D view draws y down) and the
        series' styles."""
        out = [Log("map", rr.Transform3D(mat3x3=[[1, 0, 0], [0, -1, 0], [0, 0, 1]]), None)]
        styles = {
            "plots/nis/frame_mean": ((70, 140, 255), "mean NIS of a frame"),
            "plots/nis/recent_mean": ((40, 200, 80), "recent mean NIS"),
            "plots/nis/recent_p95": ((230, 50, 50), "recent NIS 95th percentile"),
            "plots/sigma/position_m": (ESTIMATE, "position sigma (m)"),
            "plots/sigma/error_m": ((230, 50, 50), "position error vs truth (m)"),
            "plots/loop/rate_hz": ((70, 140, 255), "loop rate (Hz)"),
            "plots/loop/target_hz": (TRUTH, "target rate (Hz)"),
            "plots/misses/deadline_misses": ((230, 50, 50), "deadline misses (total)"),
            "plots/map/landmarks": (LANDMARK, "landmarks mapped"),
            "plots/map/initializing": (CANDIDATE, "initializing"),
        }
        out += [Log(p, rr.SeriesLines(colors=[c], names=[n]), None) for p, (c, n) in styles.items()]
        return out

    # --- messages --------------------------------------------------------------------------
    def on(self, leaf: str, msg: Any, wall: float | None = None) -> list[Log]:
        """One decoded message of ``leaf`` (state, map, status, diagnostics, truth, truth_map);
        ``wall``: its arrival (s, any monotonic clock; for the loop rate only)."""
        if not isinstance(msg, dict):
            return []
        handler = getattr(self, f"_on_{leaf}", None)
        if handler is None:
            return []
        self.counts[leaf] += 1
        return handler(msg, wall)

    def _on_state(self, m: Any, wall: float | None) -> list[Log]:
        t = m.get("t")
        x, y, psi, cov = m.get("x"), m.get("y"), m.get("psi"), m.get("cov")
        if not _finite(t, x, y, psi) or not isinstance(cov, list) or len(cov) != 25:
            return []  # waiting for IMU: nothing to draw yet
        self.pose = (x, y, psi)
        P = np.array(cov, dtype=float).reshape(5, 5)
        out = [
            Log("map/estimate/vehicle", rr.Points2D([(x, y)], radii=[_ui(5.0)], colors=[ESTIMATE],
                                                    labels=[str(m.get("status", ""))]), t),
            Log("map/estimate/heading", rr.Arrows2D(origins=[(x, y)], vectors=[(4 * math.cos(psi), 4 * math.sin(psi))],
                                                    colors=[ESTIMATE]), t),
            Log("map/estimate/ellipse", rr.LineStrips2D([ellipse(x, y, P[3, 3], P[3, 4], P[4, 4])],
                                                        colors=[ESTIMATE], radii=[_ui(1.5)]), t),
            Log("plots/sigma/position_m", rr.Scalars(math.sqrt(max(P[3, 3], P[4, 4], 0.0))), t),
        ]
        out += self._paths["estimate"].add(t, x, y, self, "map/estimate/trajectory", ESTIMATE)
        true = self.truth_at(t)
        if true is not None:
            out.append(Log("plots/sigma/error_m", rr.Scalars(math.hypot(x - true[0], y - true[1])), t))
        flags = m.get("flags") if isinstance(m.get("flags"), list) else []
        key = (str(m.get("status")), tuple(str(f) for f in flags))
        if key != self._status:
            self._status = key
            level = "INFO" if key[0] == "tracking" else "WARN"
            out.append(Log("log/status", rr.TextLog(f"{key[0]} {','.join(key[1]) or '-'}", level=level), t))
        return out

    def _on_map(self, m: Any, wall: float | None) -> list[Log]:
        t = m.get("t")
        if not _finite(t):
            return []
        lms = [r for r in _list(m, "landmarks") if isinstance(r, list) and len(r) == 6 and _finite(*r[1:])]
        cands = [r for r in _list(m, "initializing") if isinstance(r, list) and len(r) == 4]
        placed = [r for r in cands if _finite(r[2], r[3])]
        out = [
            Log("map/landmarks/points", rr.Points2D([(r[1], r[2]) for r in lms], radii=[_ui(3.5)], colors=[LANDMARK],
                                                    labels=[str(r[0]) for r in lms], show_labels=True), t),
            Log("map/landmarks/ellipses", rr.LineStrips2D([ellipse(*r[1:]) for r in lms], colors=[LANDMARK],
                                                          radii=[_ui(1.0)]), t),
            Log("map/initializing", rr.Points2D([(r[2], r[3]) for r in placed], radii=[_ui(3.0)], colors=[CANDIDATE],
                                                labels=[f"{r[0]} ({r[1]})" for r in placed], show_labels=True), t),
            Log("plots/map/landmarks", rr.Scalars(len(lms)), t),
            Log("plots/map/initializing", rr.Scalars(len(cands)), t),
        ]
        return out

    def _on_status(self, m: Any, wall: float | None) -> list[Log]:
        t, pan = m.get("t"), m.get("pan")
        fields = _list(m, "fields")
        records = _list(m, "records")
        if not _finite(t) or not isinstance(fields, list):
            return []
        col = {name: i for i, name in enumerate(fields)}
        need = ("id", "kind", "fused", "nis")
        if any(k not in col for k in need):
            return []
        rows = [r for r in records if isinstance(r, list) and len(r) == len(fields)]
        nis = [r[col["nis"]] for r in rows if r[col["kind"]] == "landmark" and _finite(r[col["nis"]])]
        out = []
        if nis:
            out.append(Log("plots/nis/frame_mean", rr.Scalars(float(np.mean(nis))), t))
        if self.pose is None or not _finite(pan) or "bearing" not in col:
            return out  # an older service: no pan or bearings to draw rays with
        x, y, psi = self.pose
        axis = psi + pan
        half = 0.5 * self.fov
        r = self.max_range
        edge = [(x + r * math.cos(axis + a), y + r * math.sin(axis + a)) for a in np.linspace(-half, half, 25)]
        out.append(Log("map/camera/fov", rr.LineStrips2D([[(x, y), *edge, (x, y)]], colors=[CAMERA], radii=[_ui(1.0)]), t))
        rays: dict[str, list] = {k: [] for k in FATE_COLOURS}
        seen = set()
        for rec in rows:
            lid, kind, z = rec[col["id"]], rec[col["kind"]], rec[col["bearing"]]
            if not isinstance(lid, int) or kind not in CURRENT_KINDS or lid in seen or not _finite(z):
                continue
            seen.add(lid)
            a = axis + z
            rays[fate(kind, bool(rec[col["fused"]]))].append([(x, y), (x + r * math.cos(a), y + r * math.sin(a))])
        for name, strips in rays.items():
            out.append(Log(f"map/camera/{name}", rr.LineStrips2D(strips, colors=[FATE_COLOURS[name]], radii=[_ui(1.0)]), t))
        return out

    def _on_diagnostics(self, m: Any, wall: float | None) -> list[Log]:
        t = m.get("t")
        loop: Any = m.get("loop") if isinstance(m.get("loop"), dict) else {}
        nis: Any = m.get("nis") if isinstance(m.get("nis"), dict) else {}
        if not _finite(t):
            return []
        out = []
        for key, path in (("mean_recent", "plots/nis/recent_mean"), ("p95_recent", "plots/nis/recent_p95")):
            if _finite(nis.get(key)):
                out.append(Log(path, rr.Scalars(nis[key]), t))
        ticks: Any = loop.get("ticks")
        rate: Any = loop.get("rate_hz")  # the service's average since its start
        if wall is not None and _finite(ticks):
            if self._diag_prev is not None and wall > self._diag_prev[0] and ticks >= self._diag_prev[1]:
                rate = (ticks - self._diag_prev[1]) / (wall - self._diag_prev[0])  # over the last interval
            self._diag_prev = (wall, ticks)
        if _finite(rate):
            out.append(Log("plots/loop/rate_hz", rr.Scalars(rate), t))
        if _finite(loop.get("target_hz")):
            out.append(Log("plots/loop/target_hz", rr.Scalars(loop["target_hz"]), t))
        if _finite(loop.get("deadline_misses")):
            out.append(Log("plots/misses/deadline_misses", rr.Scalars(loop["deadline_misses"]), t))
        return out

    def _on_truth(self, m: Any, wall: float | None) -> list[Log]:
        t, x, y, psi = m.get("t"), m.get("x"), m.get("y"), m.get("psi")
        if not _finite(t, x, y, psi):
            return []
        if self.truth and t < self.truth[-1][0]:
            self.truth.clear()  # a restarted simulator
        self.truth.append((t, x, y))
        out = [Log("map/truth/vehicle", rr.Points2D([(x, y)], radii=[_ui(3.0)], colors=[TRUTH]), t)]
        out += self._paths["truth"].add(t, x, y, self, "map/truth/trajectory", TRUTH)
        return out

    def _on_truth_map(self, m: Any, wall: float | None) -> list[Log]:
        cam = m.get("camera") if isinstance(m.get("camera"), dict) else {}
        if _finite(cam.get("fov")) and cam["fov"] > 0:
            self.fov = float(cam["fov"])
        if _finite(cam.get("max_range")) and cam["max_range"] > 0:
            self.max_range = float(cam["max_range"])
        lms = [r for r in _list(m, "landmarks") if isinstance(r, list) and len(r) == 3 and _finite(r[1], r[2])]
        return [Log("map/truth/landmarks", rr.Points2D([(r[1], r[2]) for r in lms], radii=[_ui(2.5)], colors=[TRUTH],
                                                       labels=[str(r[0]) for r in lms], show_labels=False), None)]


class _Path:
    """A path drawn as one line strip: a point per ``trail_step`` of data time, re-logged whole
    every ``trail_points`` new points (and at its first): about once a second of data time, and
    no more often when messages come thinned out (a run at k times real time)."""

    def __init__(self):
        self.points: list[tuple[float, float]] = []
        self.t_point = -math.inf
        self.n_logged = 0

    def add(self, t, x, y, vm: ViewModel, path: str, colour) -> list[Log]:
        if t < self.t_point:  # the clock went back (a restarted source): start a new path
            self.points, self.n_logged = [], 0
        if t - self.t_point < vm.trail_step - _EPS and self.points:
            return []
        self.points.append((x, y))
        self.t_point = t
        if self.n_logged and len(self.points) - self.n_logged < vm.trail_points:
            return []
        self.n_logged = len(self.points)
        return [Log(path, rr.LineStrips2D([self.points], colors=[colour], radii=[_ui(1.0)]), t)]


def blueprint() -> rrb.Blueprint:
    """The map on the left, the time series on the right, the status log under them."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="map", name="map (x right, y up; 3-sigma ellipses)"),
                rrb.TextLogView(origin="log", name="status"),
                row_shares=[5, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="plots/nis", name="NIS"),
                rrb.TimeSeriesView(origin="plots/sigma", name="position sigma and error (m)"),
                rrb.TimeSeriesView(origin="plots/loop", name="loop rate (Hz)"),
                rrb.TimeSeriesView(origin="plots/misses", name="deadline misses"),
                rrb.TimeSeriesView(origin="plots/map", name="landmarks"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="collapsed", timeline="t", play_state="following"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
    )


def log_all(rec: rr.RecordingStream, items: list[Log]) -> None:
    for it in items:
        if it.t is None:
            rec.log(it.path, it.item, static=True)
        else:
            rec.set_time("t", duration=float(it.t))
            rec.log(it.path, it.item)
