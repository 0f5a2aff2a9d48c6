"""A/B of i2ACR with and without the PnP cross-check for large steps (I2ACRConfig.pnp_large_steps)
on the benchmarks/table1.py scenes: 8 sites (4 constant, 4 varied light) x RUNS, 40 mm / 3 deg start.

    .venv/bin/python benchmarks/pnp_ab.py [WIDTH=640] [RUNS=1]
"""
import sys, math, json
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parent)); sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import table1
from acr.twin.scene import parse_scene
from acr.twin.twin_rig import TwinRig
from acr.daemon.inspection import InspectionConfig, capture_reference, run_inspection
from acr.daemon.observer import InspectionObserver
from acr.estimation.acr_policy import I2ACRPolicy, I2ACRConfig
config = InspectionConfig(afd_every_iteration=False, reference_planes=False)
width = int(sys.argv[1]) if len(sys.argv) > 1 else 640
height = 427 if width == 640 else int(round(width * 2 / 3))
rows = []
for name, light, d in table1.scene_dicts(width, height, 8):
    scene = parse_scene(d, source=name, base_dir=table1.BASE_SCENE.parent)
    for run in range(int(sys.argv[2]) if len(sys.argv) > 2 else 1):
        rig = TwinRig(scene, seed=run)
        ref = capture_reference(rig, scene.name, config, InspectionObserver())
        for pnp in (False, True):
            rig.set_epoch("inspection")
            rig.disturb(1000 + run, translation_m=0.04, rotation_rad=math.radians(3.0))
            res = run_inspection(rig, ref, I2ACRPolicy(I2ACRConfig(pnp_large_steps=pnp)), config, InspectionObserver())
            errs = [round(r.true_error_mm, 2) for r in res.per_iteration]
            print(f"{name} run {run} pnp={pnp}: {res.outcome.value} it={res.iterations} AFD={res.afd_px:.3f} "
                  f"err={res.final_error_mm:.3f} mm errs={errs}", flush=True)
            rows.append((light, pnp, res.iterations, res.afd_px, res.final_error_mm, res.outcome.value))
for light in ("constant", "varied"):
    for pnp in (False, True):
        r = [x for x in rows if x[0] == light and x[1] == pnp]
        print(light, "pnp" if pnp else "base", "iters %.2f" % (sum(x[2] for x in r) / len(r)),
              "afd %.3f" % (sum(x[3] for x in r) / len(r)), "err %.3f" % (sum(x[4] for x in r) / len(r)),
              [x[5] for x in r])
