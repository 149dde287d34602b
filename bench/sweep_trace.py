"""The vehicle's errors against its sigmas every 10 s of one run (filter only): heading, position,
velocity, as bench/sweep_probe.py's notes in docs/estimator.md read them.

    python bench/sweep_trace.py webmap_slow_sweep 7205
"""
import math
import sys

import numpy as np

from service.estimator.filter import EkfSlam
from service.estimator.initializers.constrained import ConstrainedInitializer
from service.estimator.initializers.delayed import DelayedParams
from service.estimator.sequencer import Sequencer
from service.samples import BearingFrame
from sim.evaluation.runner import filter_config_for, models_for, vehicle_errors
from sim.simulate import simulate
scen, seed = sys.argv[1], int(sys.argv[2])
jac = sys.argv[3] if len(sys.argv) > 3 else "fej"  # or "standard"
run = simulate(scen, seed)
cfg = filter_config_for(run) if jac == "fej" else filter_config_for(run, jacobians=jac)
init = ConstrainedInitializer(DelayedParams())
filt = EkfSlam(cfg, init, t0=0.0, **models_for(run))
seq = Sequencer(filt)
rows = []
nlm_prev = 0
for e in run.events():
    for res in seq.add(e):
        if isinstance(res.sample, BearingFrame):
            x = filt.state.x[:5].copy(); P = filt.state.P_vehicle.copy()
            err = vehicle_errors(run, np.array([res.t]), x[None])[0]
            eh = err[0] / math.sqrt(P[0, 0])
            ep = err[3:5]; Pp = P[3:5, 3:5]
            npos = float(ep @ np.linalg.solve(Pp, ep))
            # landmark NEES relative to vehicle for mapped landmarks
            lms = filt.landmark_estimates()
            ev = err[1:3]; Pv = P[1:3,1:3]; nv = float(ev @ np.linalg.solve(Pv, ev))
            rows.append((res.t, eh, npos, len(lms), math.degrees(math.sqrt(P[0,0])), float(np.hypot(*ep)), math.sqrt(np.trace(Pp)), nv, err[1]/math.sqrt(P[1,1])))
rows = np.array(rows)
for a in np.arange(0, rows[-1,0], 10):
    m = (rows[:,0] >= a) & (rows[:,0] < a+10)
    r = rows[m]
    print(f"{a:5.0f}s heading z {r[:,1].mean():+6.2f} (rms {np.sqrt((r[:,1]**2).mean()):5.2f}) sigma_psi {r[:,4].mean():5.2f} deg  pos NEES {r[:,2].mean():6.2f}  pos err {r[:,5].mean():5.2f} sigma {r[:,6].mean():5.2f}  lms {int(r[-1,3])}  vel NEES {r[:,7].mean():5.2f} vx z {r[:,8].mean():+5.2f}")
