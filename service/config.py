"""The service configuration: embedded defaults, a TOML file, environment variables, flags.

One schema below holds every key with its default, unit and meaning; ``bslam config
--print-defaults`` prints it as TOML. Precedence: defaults < file < environment < flags.
Environment variables are ``BSLAM_<SECTION>_<KEY>`` (e.g. ``BSLAM_ZENOH_LISTEN``), plus the
short forms ``BSLAM_LISTEN``, ``BSLAM_CONNECT``, ``BSLAM_VEHICLE``, ``BSLAM_IMU``.
A bad value fails at start with a message naming the key and the reason.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from .estimator.filter import FilterConfig, check_relinearizable
from .estimator.initializers import NAMES, make_initializer
from .estimator.initializers.delayed import DelayedParams
from .estimator.initializers.inverse_depth import InverseDepthParams
from .estimator import body_velocity, odometry, range_update
from .fusion import GapModel
from .samples import Limits
from .protocol import Keys, check_key_part


class ConfigError(ValueError):
    pass


# Defaults live with the code that uses them; this schema gives each its unit and meaning.
_F, _L, _G, _D, _I = FilterConfig(), Limits(), GapModel(), DelayedParams(), InverseDepthParams()

# section -> key -> (default, unit, meaning)
SCHEMA: dict[str, dict[str, tuple[Any, str, str]]] = {
    "zenoh": {
        "mode": ("peer", "", "zenoh session mode: peer, client or router"),
        "listen": (["tcp/127.0.0.1:7447"], "", "endpoints to listen on (a peer routes for its clients)"),
        "connect": ([], "", "endpoints to connect to"),
        "multicast_scouting": (False, "", "find peers by multicast (off: explicit endpoints only)"),
        "config_file": ("", "", "a full zenoh JSON5 configuration; the keys above override it"),
        "prefix": ("bslam", "", "first chunk(s) of every key"),
        "vehicle": ("v1", "", "vehicle id: keys are <prefix>/<vehicle>/..."),
    },
    "loop": {
        "rate_hz": (100.0, "Hz", "fixed-rate tick: inputs fused, state published"),
        "map_rate_hz": (5.0, "Hz", "map publication rate"),
        "diagnostics_rate_hz": (1.0, "Hz", "diagnostics publication rate"),
        "latency": (0.15, "s", "a bearing frame up to this much older than the newest IMU sample is still fused at its own time"),
        "max_future": (2.0, "s", "inputs further ahead of the newest IMU sample are rejected"),
        "log_interval": (5.0, "s", "rejections are logged at most once per reason per interval"),
        "tick_budget": (0.5, "", "share of a tick period spent on inputs; the rest waits for the next tick"),
        "fusion_thread": (True, "", "fuse on a worker thread, so a long update never holds back a state publication (off: inline on the loop)"),
        "state_on_motion": (True, "", "publish a state as soon as a motion sample (IMU) arrives, not only on the tick (least latency)"),
        "max_pending_jobs": (4000, "", "fusion jobs queued at most; beyond, inputs wait in the inbox (and it drops the excess, flagged)"),
        "realtime_priority": (0, "", "SCHED_FIFO priority (1-99) of the loop thread, so other processes on the computer cannot delay a tick; 0: the normal scheduler. Needs CAP_SYS_NICE or RLIMIT_RTPRIO >= it (docker run --ulimit rtprio=N); refused, the loop runs normally and diagnostics say why"),
        "inbox_max_bytes": (8 * 1024 * 1024, "B", "input bytes held between ticks; beyond, new records are dropped and counted"),
        "inbox_max_records": (20000, "", "input records held between ticks; beyond, new records are dropped and counted"),
    },
    "limits": {
        "gyro_max": (_L.gyro_max, "rad/s", "gyro full scale: a larger |wz| is rejected (out_of_range)"),
        "accel_max": (_L.accel_max, "m/s^2", "accelerometer full scale: a larger |fx| or |fy| is rejected"),
        "pan_max": (_L.pan_max, "rad", "largest |pan| accepted"),
        "sigma_min": (_L.sigma_min, "rad", "smallest bearing sigma accepted in a frame"),
        "sigma_max": (_L.sigma_max, "rad", "largest bearing sigma accepted in a frame"),
        "time_max": (_L.time_max, "s", "largest |t| accepted"),
        "speed_max": (_L.speed_max, "m/s", "largest |v| of wheel odometry accepted"),
        "range_min": (_L.range_min, "m", "smallest range beside a bearing accepted (else the frame is out_of_range)"),
        "range_max": (_L.range_max, "m", "largest range beside a bearing accepted"),
    },
    "health": {
        "imu_timeout": (0.5, "s", "no IMU accepted this long (wall clock): status stale"),
        "camera_timeout": (2.0, "s", "no frame accepted this long, once frames came: flag camera_stale"),
        "hold": (5.0, "s", "an event flag stays raised this long (data time)"),
        "fusion_lag_max": (0.5, "s", "fusion work handed over and not done yet, in data time, beyond this (a fusion job that does not end, a worker behind): flag fusion_behind, status degraded"),
        "rejoin_after": (10, "", "consecutive IMU samples on a new clock before the filter re-anchors to it"),
        "min_frame_interval": (0.02, "s", "a frame this close to an accepted one is a duplicate or a flood (rejected): cameras here run at 5-20 Hz"),
        "gap_yaw_rate": (_G.yaw_rate, "rad/s", "unknown yaw rate assumed during an IMU outage (1 sigma)"),
        "gap_accel": (_G.accel, "m/s^2", "unknown acceleration assumed during an IMU outage (1 sigma)"),
        "gap_max_speed": (_G.max_speed, "m/s", "cap on the velocity sigma grown by an outage"),
        "unknown_gap": (_G.unknown_gap, "s", "outage assumed when a clock jump hides its length"),
        "snapshot_interval": (5.0, "s", "a known-good copy of the filter is kept this often (data time) for repairs"),
        "relocalized_sigma": (2.0, "m", "after a reset, relocalized once the position sigma is under this (or back near its value before)"),
        "divergence_recovery_interval": (30.0, "s", "at most one divergence recovery this often (data time)"),
        "divergence_sigmas": ([0.5, 0.02, 0.02, 1.0, 1.0], "rad, m/s, m/s, m, m", "a divergence grows the vehicle's [psi, vx, vy, x, y] by these standard deviations (heading above all: velocity grown too would absorb the heading's innovations)"),
    },
    "imu": {
        "source": ("zenoh", "", "zenoh (samples on <prefix>/<vehicle>/imu), sim (in-process simulator) or mavlink"),
    },
    "sim": {
        "scenario": ("webmap", "", "scenario name or TOML path, for --imu sim and bslam sim"),
        "seed": (0, "", "random seed of the simulated noise"),
        "speed": (1.0, "", "simulated seconds per wall-clock second"),
        "epoch": (0.0, "s", "the shared clock's value at simulated time 0"),
    },
    "mavlink": {
        "url": ("udpin:0.0.0.0:14550", "", "pymavlink connection string (udpin:, tcp:, serial device, .tlog file)"),
        "rate_hz": (100.0, "Hz", "IMU rate asked of the autopilot"),
        "system_id": (1, "", "the autopilot's MAVLink system id; other systems are ignored and counted"),
        "fallback_after": (3.0, "s", "without HIGHRES_IMU this long, ask for SCALED_IMU, then RAW_IMU"),
        "link_timeout": (5.0, "s", "no message from the autopilot this long: the link is dead, reconnect with back-off"),
        "retry_preferred_every": (10.0, "s", "on a fallback IMU message, ask for HIGHRES_IMU again this often"),
        "odometry_rate_hz": (0.0, "Hz", "send the estimate back as ODOMETRY at this rate (0: off)"),
        "gimbal_pan": (False, "", "frames without a pan get the gimbal's (GIMBAL_DEVICE_ATTITUDE_STATUS), interpolated"),
    },
    "filter": {
        "gyro_density": (_F.imu_density[0], "rad/s/sqrt(Hz)", "gyro white-noise density"),
        "accel_density": (_F.imu_density[1], "m/s^2/sqrt(Hz)", "accelerometer white-noise density"),
        "sigma_bearing": (_F.sigma_bearing, "rad", "bearing noise when a frame gives no sigma"),
        "gate": (_F.gate, "", "NIS gate per bearing (chi-square(1) 99%)"),
        "max_landmarks": (_F.max_landmarks, "", "map size the state is preallocated for"),
        "max_clones": (_F.max_clones, "", "pose clones held by a delayed initializer at once"),
        "max_dt": (_F.max_dt, "s", "longest IMU interval integrated in one step"),
        "jacobians": (_F.jacobians, "", "fej (first-estimates), standard, or oc (observability-constrained: latest estimates, blind to the unobservable rotation)"),
        "iterations": (_F.iterations, "", "re-linearizations of a frame's bearing mean when its EKF step is far from linear (0: the plain EKF step)"),
        "iteration_threshold": (_F.iteration_threshold, "sigma", "iterate a frame when re-linearizing moves a predicted bearing by more than this"),
        "relinearize_every": (_F.relinearize_every, "frames", "re-solve everything the filter has used as a batch this often and reset the state from it (0: off; a prototype: memory and cost grow with the run, docs/estimator.md)"),
        "relinearize_window": (_F.relinearize_window, "frames", "bound the re-solves to the last this many frames (a multiple of relinearize_every), the filter's state at the window's start as their prior (0: the whole past)"),
        "relinearize_bearings": (_F.relinearize_bearings, "", "the bearings a re-solve uses: fused (the filter's own); ungated or all are diagnostics"),
        "second_order_bearings": (_F.second_order_bearings, "", "a mapped landmark's bearing variance gets the bearing's second-order term (a loop closing after a drift is not fused as if linear)"),
        "max_landmark_spread": (_F.max_landmark_spread, "deg", "with second_order_bearings: a bearing whose landmark alone spreads its prediction past this is not fused (status nonlinear); 0: off (docs/estimator.md)"),
        "motion": ("imu", "", "the propagation input: a registered motion source (imu, or odometry for a wheeled robot without an IMU; service/sensors.py)"),
        "sigma_range": (range_update.SIGMA_RANGE, "m", "noise of a range beside a bearing ([id, bearing, range] in a frame)"),
        "x0": (list(_F.x0), "rad, m/s, m/s, m, m", "initial [psi, vx, vy, x, y]: at rest at the origin, heading 0"),
        "sigma0": (list(_F.P0_sigma), "same", "initial standard deviations"),
    },
    "odometry": {
        "speed_density": (odometry.DEFAULT_DENSITY[0], "m/s/sqrt(Hz)", "wheel odometry as the motion input: forward-speed noise density"),
        "yaw_rate_density": (odometry.DEFAULT_DENSITY[1], "rad/s/sqrt(Hz)", "wheel odometry as the motion input: yaw-rate noise density"),
        "lateral_density": (odometry.DEFAULT_DENSITY[2], "m/s/sqrt(Hz)", "wheel odometry as the motion input: lateral slip of a non-slipping vehicle"),
        "speed_scale": (1.0, "", "calibration: true forward speed over the reported one"),
        "yaw_rate_scale": (1.0, "", "calibration: true yaw rate over the reported one"),
        "sigma_forward": (body_velocity.SIGMA_FORWARD, "m/s", "beside an IMU: noise of the measured forward speed"),
        "sigma_lateral": (body_velocity.SIGMA_LATERAL, "m/s", "beside an IMU: noise of the zero lateral speed (how well the tyres grip)"),
    },
    "checkpoint": {
        "path": ("", "", "checkpoint file of the filter (the map), for bslam run --resume; empty: off (docs/checkpoint.md)"),
        "interval": (5.0, "s", "a checkpoint is written this often (wall clock) and at a clean shutdown"),
    },
    "initializer": {
        "name": ("constrained", "", "constrained, parallax-threshold, first-pair or inverse-depth"),
        # The delayed initializers (constrained, parallax-threshold, first-pair): docs/method.md.
        "alpha_min": (_D.alpha_min, "rad", "delayed: least parallax of a pair (and pi - alpha_min the most)"),
        "kappa": (_D.kappa, "", "delayed: the parallax must exceed kappa of its own standard deviations"),
        "r_min": (_D.r_min, "m", "delayed: both ranges along the pair's rays at least this"),
        "r_max": (_D.r_max, "m", "delayed: both ranges along the pair's rays at most this"),
        "rel_sigma_max": (_D.rel_sigma_max, "", "constrained: initialize once the best pair's sqrt(trace Sigma) is under this fraction of its range"),
        "rel_sigma_max_forced": (_D.rel_sigma_max_forced, "", "constrained: the looser bound when a candidate must be decided (lost, too old, buffer full)"),
        "min_store_parallax": (_D.min_store_parallax, "rad", "delayed: a sighting is stored (cloned) once its ray turned this much from the last stored one"),
        "max_sightings": (_D.max_sightings, "", "delayed: sightings stored per candidate, at most"),
        "lost_timeout": (_D.lost_timeout, "s", "delayed: a candidate not seen this long is decided now"),
        "max_wait": (_D.max_wait, "s", "delayed: a candidate older than this is decided now"),
        "hopeless_after": (_D.hopeless_after, "", "delayed: sightings after which a candidate with no admissible pair may be evicted when the clone budget is full"),
        "early": (_D.early, "", "delayed: none, or inverse-depth: a candidate is also an inverse-depth feature whose bearings update the vehicle at once; the pair still decides when to commit (docs/method.md#inverse-depth-features)"),
        "unpaired": (_D.unpaired, "", "delayed: a candidate decided without a good enough pair has its landmark marginalized out of its stored rays, which then constrain the poses that saw it (marginalize), is dropped with them (drop), becomes an inverse-depth feature from them fused one by one from the depth prior (inverse-depth), or an inverse-depth feature placed from all its rays at once with no depth prior (ray-feature; marginalized when they do not meet); docs/estimator.md#the-forward-camera"),
        "ray_feature_rel_sigma": (_D.ray_feature_rel_sigma, "", "delayed, unpaired = ray-feature: a candidate becomes a feature only if its rays fix the inverse depth to this fraction of itself (else marginalized)"),
        "ray_feature_min_evidence": (_D.ray_feature_min_evidence, "", "delayed, unpaired = ray-feature: a candidate becomes a feature only if its rays fit its point better than infinity by this likelihood ratio (6.63: chi-square(1) 99%), else dropped; 0: no such test"),
        "ray_feature_rows": (_D.ray_feature_rows, "", "delayed, unpaired = ray-feature: a feature's later bearings linearized at its first estimate (first) or its latest (latest); -second-order: their variance grows by the bearing's second-order term (docs/estimator.md)"),
        "ray_feature_iterations": (_D.ray_feature_iterations, "", "delayed, unpaired = ray-feature with latest rows: a frame's feature bearings are fused by the iterated EKF, re-linearized up to this many times, when one EKF step is not nearly linear (a feature of uncertain depth passed close); 0: off (docs/estimator.md)"),
        "ray_feature_iteration_threshold": (_D.ray_feature_iteration_threshold, "sigma", "delayed: iterate when one EKF step moves a predicted feature bearing more than this many bearing sigmas off its linear prediction"),
        "ray_feature_convert": (_D.ray_feature_convert, "", "delayed, unpaired = ray-feature: a feature converts to a point by the linearity index (linearity), or never: it keeps its rows and stays a pending feature"),
        "full_buffer": (_D.full_buffer, "", "delayed: a full sighting buffer forces a decision (decide), or is only thinned so the candidate waits for a better pair (thin)"),
        # Inverse depth (Civera): docs/method.md.
        "rho0": (_I.rho0, "1/m", "inverse-depth (and the delayed initializers' features, initializer.early/unpaired): initial inverse depth of a feature"),
        "sigma_rho": (_I.sigma_rho, "1/m", "inverse-depth: its standard deviation"),
        "linearity_threshold": (_I.linearity_threshold, "", "inverse-depth: convert to a point once the linearity index is under this"),
        "params": ({}, "", "legacy: overrides of the keys above as one table (they win over them)"),
    },
}

SHORT_ENV = {
    "BSLAM_LISTEN": ("zenoh", "listen"),
    "BSLAM_CONNECT": ("zenoh", "connect"),
    "BSLAM_VEHICLE": ("zenoh", "vehicle"),
    "BSLAM_IMU": ("imu", "source"),
}


def defaults() -> dict:
    return {s: {k: json.loads(json.dumps(v[0])) for k, v in keys.items()} for s, keys in SCHEMA.items()}


def _coerce(section: str, key: str, value: Any, from_text: bool = False):
    """Check ``value`` against the default's type; text (env, flags) is parsed first."""
    default = SCHEMA[section][key][0]
    name = f"{section}.{key}"
    if from_text and isinstance(value, str) and not isinstance(default, str):
        if isinstance(default, list) and not value.strip().startswith("["):
            value = [v for v in value.split(",") if v]
        else:
            try:
                value = json.loads(value.lower() if isinstance(default, bool) else value)
            except json.JSONDecodeError:
                raise ConfigError(f"{name}: cannot parse {value!r}") from None
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            value = float(value)
            if not math.isfinite(value):
                raise ConfigError(f"{name}: must be finite, got {value}")
    elif isinstance(default, list):
        ok = isinstance(value, list)
    elif isinstance(default, dict):
        ok = isinstance(value, dict)
    else:
        ok = isinstance(value, str)
    if not ok:
        raise ConfigError(f"{name}: expected {type(default).__name__}, got {value!r}")
    return value


def merge(cfg: dict, updates: dict, origin: str, from_text: bool = False) -> None:
    for section, table in updates.items():
        if section not in SCHEMA:
            raise ConfigError(f"{section}: unknown section ({origin}); known: {', '.join(SCHEMA)}")
        if not isinstance(table, dict):
            raise ConfigError(f"{section}: expected a table ({origin})")
        for key, value in table.items():
            if key not in SCHEMA[section]:
                raise ConfigError(f"{section}.{key}: unknown key ({origin})")
            cfg[section][key] = _coerce(section, key, value, from_text)


def load(path: str | None = None, env: dict | None = None, overrides: dict | None = None,
         base: dict | None = None) -> "ServiceConfig":
    """``base`` (default: the embedded defaults) < file < environment < ``overrides``."""
    cfg = defaults() if base is None else json.loads(json.dumps(base))
    if path:
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {path}: not found") from None
        except UnicodeDecodeError as e:
            raise ConfigError(f"config file {path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
        except OSError as e:
            raise ConfigError(f"config file {path}: {e.strerror or e}") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config file {path}: {e}") from None
        merge(cfg, data, path)
    environ: Mapping[str, str] = os.environ if env is None else env
    from_env: dict = {}
    for var, (section, key) in SHORT_ENV.items():
        if var in environ:
            from_env.setdefault(section, {})[key] = environ[var]
    for section, keys in SCHEMA.items():
        for key in keys:
            var = f"BSLAM_{section.upper()}_{key.upper()}"
            if var in environ:
                from_env.setdefault(section, {})[key] = environ[var]
    merge(cfg, from_env, "environment", from_text=True)
    if overrides:
        merge(cfg, overrides, "command line", from_text=True)
    return ServiceConfig.from_dict(cfg)


def adopt(recorded: dict) -> tuple[dict, list[str]]:
    """A configuration written by some version (a recording's): the keys this version knows
    take the recorded values, the others their defaults. Returns it with a note per key that
    is ignored (unknown here, or of the wrong type) or missing (its default used)."""
    cfg, notes = defaults(), []
    for section, table in recorded.items():
        if section not in SCHEMA or not isinstance(table, dict):
            notes.append(f"{section}: recorded section unknown to this version, ignored")
            continue
        for key, value in table.items():
            if key not in SCHEMA[section]:
                notes.append(f"{section}.{key}: recorded key unknown to this version, ignored")
                continue
            try:
                cfg[section][key] = _coerce(section, key, value)
            except ConfigError as e:
                notes.append(f"{e}: recorded value ignored, default {cfg[section][key]!r} used")
    for section, keys in SCHEMA.items():
        for key in keys:
            if not isinstance(recorded.get(section), dict) or key not in recorded[section]:
                notes.append(f"{section}.{key}: not in the recording, default {cfg[section][key]!r} used")
    return cfg, notes


def differences(a: dict, b: dict) -> list[tuple[str, Any, Any]]:
    """``(section.key, a's value, b's value)`` for every key whose values differ."""
    out = []
    for section in sorted(set(a) | set(b)):
        ta, tb = a.get(section) or {}, b.get(section) or {}
        for key in sorted(set(ta) | set(tb)):
            va, vb = ta.get(key), tb.get(key)
            if va != vb or type(va) is not type(vb):
                out.append((f"{section}.{key}", va, vb))
    return out


@dataclass
class ServiceConfig:
    raw: dict
    keys: Keys
    filter: FilterConfig

    @classmethod
    def from_dict(cls, cfg: dict) -> "ServiceConfig":
        z, lp, f, ini = cfg["zenoh"], cfg["loop"], cfg["filter"], cfg["initializer"]
        if z["mode"] not in ("peer", "client", "router"):
            raise ConfigError(f"zenoh.mode: must be peer, client or router, got {z['mode']!r}")
        for k in ("listen", "connect"):
            for e in z[k]:
                if not isinstance(e, str) or "/" not in e:
                    raise ConfigError(f"zenoh.{k}: {e!r} is not an endpoint like tcp/127.0.0.1:7447")
        try:
            keys = Keys(check_key_part("zenoh.prefix", z["prefix"]), check_key_part("zenoh.vehicle", z["vehicle"]))
        except ValueError as e:
            raise ConfigError(str(e)) from None
        for k in ("rate_hz", "map_rate_hz", "diagnostics_rate_hz"):
            if not 0.1 <= lp[k] <= 1000:
                raise ConfigError(f"loop.{k}: must be in [0.1, 1000] Hz, got {lp[k]}")
        if not 0.05 <= lp["max_future"] <= 3600:
            raise ConfigError(f"loop.max_future: must be in [0.05, 3600] s, got {lp['max_future']}")
        if lp["latency"] < 0 or lp["latency"] > 5:
            raise ConfigError(f"loop.latency: must be in [0, 5] s, got {lp['latency']}")
        if not 0.05 <= lp["tick_budget"] <= 0.95:
            raise ConfigError(f"loop.tick_budget: must be in [0.05, 0.95], got {lp['tick_budget']}")
        for k in ("inbox_max_bytes", "inbox_max_records", "max_pending_jobs"):
            if lp[k] < 1:
                raise ConfigError(f"loop.{k}: must be >= 1, got {lp[k]}")
        if not 0 <= lp["realtime_priority"] <= 99:
            raise ConfigError(f"loop.realtime_priority: must be in [0, 99] (0: off), got {lp['realtime_priority']}")

        try:
            Limits(**cfg["limits"])
        except ValueError as e:
            raise ConfigError(str(e)) from None
        h = cfg["health"]
        for k, v in h.items():
            if isinstance(v, list):
                if len(v) != 5 or not all(isinstance(a, (int, float)) and math.isfinite(a) and a >= 0 for a in v):
                    raise ConfigError(f"health.{k}: expected 5 finite values >= 0, got {v}")
            elif not v > 0:
                raise ConfigError(f"health.{k}: must be > 0, got {v}")
        for k, v in cfg["odometry"].items():
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"odometry.{k}: must be finite and > 0, got {v}")
        if not (math.isfinite(f["sigma_range"]) and f["sigma_range"] > 0):
            raise ConfigError(f"filter.sigma_range: must be finite and > 0, got {f['sigma_range']}")
        from drivers import IMU_SOURCES

        if cfg["imu"]["source"] not in IMU_SOURCES:
            raise ConfigError(f"imu.source: must be one of {', '.join(IMU_SOURCES)}, got {cfg['imu']['source']!r}")
        if not cfg["checkpoint"]["interval"] > 0:
            raise ConfigError(f"checkpoint.interval: must be > 0 s, got {cfg['checkpoint']['interval']}")
        if cfg["sim"]["speed"] <= 0:
            raise ConfigError(f"sim.speed: must be > 0, got {cfg['sim']['speed']}")
        try:
            fc = FilterConfig(
                imu_density=(f["gyro_density"], f["accel_density"], f["accel_density"]),
                sigma_bearing=f["sigma_bearing"],
                gate=f["gate"],
                max_landmarks=f["max_landmarks"],
                max_clones=f["max_clones"],
                max_dt=f["max_dt"],
                x0=tuple(f["x0"]),
                P0_sigma=tuple(f["sigma0"]),
                jacobians=f["jacobians"],
                iterations=f["iterations"],
                iteration_threshold=f["iteration_threshold"],
                relinearize_every=f["relinearize_every"],
                relinearize_window=f["relinearize_window"],
                relinearize_bearings=f["relinearize_bearings"],
                second_order_bearings=f["second_order_bearings"],
                max_landmark_spread=f["max_landmark_spread"],
            )
            fc.validate()
        except (ValueError, TypeError) as e:
            raise ConfigError(f"filter: {e}") from None
        from .sensors import SENSORS

        motion = SENSORS.get(f["motion"])
        if motion is None or motion.motion is None:
            sources = ", ".join(m.kind for m in SENSORS if m.motion is not None)
            raise ConfigError(f"filter.motion: {f['motion']!r} is not a motion source ({sources})")
        if ini["name"] not in NAMES:
            raise ConfigError(f"initializer.name: unknown {ini['name']!r}; choose one of {', '.join(NAMES)}")
        try:
            initializer = make_initializer(**initializer_args(ini))
        except ValueError as e:
            raise ConfigError(f"initializer: {e}") from None
        if fc.relinearize_every:  # what the filter would refuse when built, said at load by key
            try:
                check_relinearizable(f["motion"] == "imu", initializer)
            except ValueError as e:
                raise ConfigError(f"filter.{e}") from None
        return cls(cfg, keys, fc)

    def section(self, name: str) -> dict:
        return self.raw[name]

    @property
    def motion_input(self) -> str:
        return self.raw["filter"]["motion"]

    def make_initializer(self):
        return make_initializer(**initializer_args(self.raw["initializer"]))


def initializer_args(section: dict) -> dict:
    """The ``initializer`` section as ``make_initializer`` arguments: the chosen initializer's
    own keys, then the legacy ``params`` table over them."""
    if section["name"] == "inverse-depth":
        keys = list(dataclasses.fields(InverseDepthParams))
    else:
        keys = list(dataclasses.fields(DelayedParams))
        chosen = {k: section["params"].get(k, section[k]) for k in ("early", "unpaired")}
        if DelayedParams(**chosen).uses_features:  # the features' own keys too
            keys += dataclasses.fields(InverseDepthParams)
    args = {f.name: section[f.name] for f in keys}
    return {"name": section["name"], **args, **section["params"]}


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, dict):
        return "{}" if not v else "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return str(v)


def defaults_toml() -> str:
    lines = ["# bearing-slam service configuration: every key with its default.", ""]
    for section, keys in SCHEMA.items():
        lines.append(f"[{section}]")
        for key, (value, unit, meaning) in keys.items():
            u = f" [{unit}]" if unit else ""
            lines.append(f"{key} = {_toml_value(value)}  # {meaning}{u}")
        lines.append("")
    return "\n".join(lines)
