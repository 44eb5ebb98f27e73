"""Grasp benchmarks: MuJoCo grasp-test agreement with ACRONYM's labels, and tests per second.

Agreement: on the two real ACRONYM objects (mug, table; BRIDGER_TEST_DATA or ../shared/data),
``n`` labelled-good and ``n`` labelled-bad grasps (seeded sample) are tested with the object
collided as its single convex hull and as its CoACD convex pieces (cached under
~/.cache/bridger/coacd; the first run decomposes, ~1 min per object): how many good ones pass,
how many bad ones fail, and how many start in collision. Also tests/s (all tests, and
only the fully simulated ones) and the procedural box's tests/s.

``python -m bench.grasp [--n 100] [--out runs/bench]`` writes grasp.json and grasp.md.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
OBJECTS = {"mug": "Mug_10f6e09036350e92b3f21f1137c3c347_0.0002682457830986903.h5",
           "table": "Table_99cf659ae2fe4b87b72437fd995483b_0.009700376721042367.h5"}


def _root() -> Path:
    return Path(os.environ.get("BRIDGER_TEST_DATA", REPO.parent / "shared" / "data")) / "acronym"


def agreement(tester, poses: np.ndarray, labels: np.ndarray) -> dict:
    t0 = time.perf_counter()
    r = tester.test(poses)
    dt = time.perf_counter() - t0
    good, bad = labels, ~labels
    sim = ~r.collided
    return {"good_pass": int((r.success & good).sum()), "good": int(good.sum()),
            "bad_fail": int((~r.success & bad).sum()), "bad": int(bad.sum()),
            "good_collided": int((r.collided & good).sum()), "bad_collided": int((r.collided & bad).sum()),
            "agreement": float((r.success == labels).mean()),
            "good_pass_of_simulated": int((r.success & good & sim).sum()), "good_simulated": int((good & sim).sum()),
            "bad_fail_of_simulated": int((~r.success & bad & sim).sum()), "bad_simulated": int((bad & sim).sum()),
            "tests_per_s": len(poses) / dt, "simulated_per_s": int(sim.sum()) / dt, "wall_s": dt}


def first_config():
    """The grasp test as first written (box fingers over the whole finger length, friction 1.0,
    no start clearance, no slip limit): the "before" row."""
    from pipeline.grasp.trial import GraspTestConfig

    return GraspTestConfig(gripper="boxes", friction=1.0, start_clearance=0.0, max_slip_rad=None)


def acronym_agreement(n: int = 100, seed: int = 0, config=None, modes=("hull", "pieces")) -> dict:
    from pipeline.grasp.acronym import load_grasps
    from pipeline.grasp.decompose import convex_decomposition
    from pipeline.grasp.trial import GraspTester

    root = _root()
    out = {}
    for name, f in OBJECTS.items():
        path = root / "grasps" / f
        if not path.is_file():
            out[name] = {"skipped": f"{path} not found"}
            continue
        g = load_grasps(path)
        mesh = g.load_mesh(root)
        rng = np.random.default_rng(seed)
        gi = rng.choice(np.flatnonzero(g.labels), n, replace=False)
        bi = rng.choice(np.flatnonzero(~g.labels), n, replace=False)
        idx = np.concatenate([gi, bi])
        poses, labels = g.transforms[idx], g.labels[idx]
        rec = {}
        for mode in modes:
            if mode == "hull":
                tester = GraspTester.mesh(mesh, g.mass, config, decompose=False)
                rec[mode] = agreement(tester, poses, labels)
            else:
                t0 = time.perf_counter()
                pieces = convex_decomposition(mesh)
                t_dec = time.perf_counter() - t0
                tester = GraspTester.mesh(mesh, g.mass, config, pieces=pieces)
                rec[mode] = {**agreement(tester, poses, labels), "pieces": len(pieces),
                             "decompose_s_or_cache": t_dec}
        out[name] = rec
    return out


def procedural_rate(n: int = 200) -> dict:
    from pipeline.grasp import procedural
    from pipeline.grasp.antipodal import antipodal_candidates
    from pipeline.grasp.trial import GraspTester

    out = {}
    for cat in ("box", "mug"):
        obj = procedural.make_object(cat, seed=0, size_class="medium")
        tester = GraspTester.primitives(obj.parts, obj.mass)
        c = antipodal_candidates(obj.parts, n, seed=0)
        t0 = time.perf_counter()
        r = tester.test(c.poses)
        dt = time.perf_counter() - t0
        out[cat] = {"tests": n, "tests_per_s": n / dt, "simulated_per_s": int((~r.collided).sum()) / dt,
                    "success": int(r.success.sum()), "collided": int(r.collided.sum())}
    return out


def markdown(fig: dict) -> str:
    lines = ["| object | collision model | good pass | bad fail | agreement | good/bad start in collision | tests/s (simulated/s) |",
             "|---|---|---|---|---|---|---|"]
    for key, model in (("acronym_first_model", "first model"), ("acronym", "current default")):
        for name, rec in fig.get(key, {}).items():
            for mode, r in rec.items():
                if not isinstance(r, dict):
                    continue
                label = f"{model}, {mode}" + (f" ({r['pieces']} pieces)" if "pieces" in r else "")
                lines.append(f"| {name} | {label} | {r['good_pass']}/{r['good']} | {r['bad_fail']}/{r['bad']} | "
                             f"{r['agreement']:.2f} | {r['good_collided']}/{r['bad_collided']} | "
                             f"{r['tests_per_s']:.0f} ({r['simulated_per_s']:.0f}) |")
    lines.append("")
    for cat, r in fig["procedural"].items():
        lines.append(f"procedural {cat}: {r['tests_per_s']:.0f} tests/s ({r['simulated_per_s']:.0f} simulated/s), "
                     f"{r['success']}/{r['tests']} antipodal candidates pass")
    return "\n".join(lines) + "\n"


def run(out: Path, n: int = 100) -> dict:
    fig = {"acronym": acronym_agreement(n), "acronym_first_model": acronym_agreement(n, config=first_config()),
           "procedural": procedural_rate(), "n_per_label": n}
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "grasp.md").write_text(markdown(fig))
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("runs/bench"))
    ap.add_argument("--n", type=int, default=100, help="good and bad grasps per object")
    args = ap.parse_args()
    fig = run(args.out, args.n)
    (args.out / "grasp.json").write_text(json.dumps(fig, indent=2) + "\n")
    print(markdown(fig))


if __name__ == "__main__":
    main()
