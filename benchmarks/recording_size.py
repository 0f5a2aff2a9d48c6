"""Recording size per inspection (issue 19's targets: <= 1.5 MB at the shipped image_max_side,
<= 5 MB with full 1920 px images), from real `acr demo` runs on the emulated rig.

    nice -n 5 .venv/bin/python benchmarks/recording_size.py [--runs N] [--site-1920]

Runs `acr demo` N times on config/sim.toml (ci_small, image_max_side 640) and, with
``--site-1920``, on the tune scene barrel_vault (1920x1280) with image_max_side 1920; prints the
inspection and reference recording sizes of each run and whether `rerun rrd verify` accepts
them. Results: benchmarks/results/recording_size.{md,json}. (The 2026-12-24 figures: README.)
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TARGET_MB = {"sim.toml (640 px)": 1.5, "barrel_vault (1920 px)": 5.0}


def _config_1920(folder: Path) -> Path:
    text = (REPO / "config" / "sim.toml").read_text()
    text = re.sub(r"(?m)^image_max_side = \d+", "image_max_side = 1920", text)
    text = re.sub(r'(?m)^scene = "ci_small".*$', 'scene = "tune/barrel_vault"', text)
    path = folder / "twin1920.toml"
    path.write_text(text)
    return path


def _verify(path: Path) -> bool:
    cli = Path(sys.executable).parent / "rerun"
    r = subprocess.run([str(cli), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=300)
    return r.returncode == 0


def run_once(config: Path, work: Path) -> dict:
    acr = Path(sys.executable).parent / "acr"
    r = subprocess.run([str(acr), "demo", "--config", str(config), "--workdir", str(work), "--json", "--timeout", "900"],
                       capture_output=True, text=True, timeout=3600)
    out = {"exit_code": r.returncode}
    for kind in ("inspection", "reference"):
        files = sorted((work / "logs").glob(f"*-{kind}-*.rrd"))
        if files:
            out[f"{kind}_mb"] = round(files[-1].stat().st_size / 1e6, 3)
            out[f"{kind}_verifies"] = _verify(files[-1])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=1, help="demo runs per config (default 1)")
    ap.add_argument("--site-1920", action="store_true", help="also the 1920 px twin site (minutes per run)")
    args = ap.parse_args(argv)
    rows: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="acr-recsize-") as tmp:
        configs = {"sim.toml (640 px)": REPO / "config" / "sim.toml"}
        if args.site_1920:
            configs["barrel_vault (1920 px)"] = _config_1920(Path(tmp))
        for name, cfg in configs.items():
            rows[name] = [run_once(cfg, Path(tmp) / f"{len(rows)}-{i}") for i in range(args.runs)]
    lines = ["| config | run | exit | inspection MB | reference MB | verify | target |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, runs in rows.items():
        for i, r in enumerate(runs):
            ok = r.get("inspection_mb") is not None and r["inspection_mb"] <= TARGET_MB[name]
            lines.append(f"| {name} | {i + 1} | {r['exit_code']} | {r.get('inspection_mb', '-')} | {r.get('reference_mb', '-')} | "
                         f"{r.get('inspection_verifies', '-')}/{r.get('reference_verifies', '-')} | "
                         f"{'met' if ok else 'MISSED'} ({TARGET_MB[name]} MB) |")
    table = "\n".join(lines)
    print(table)
    results = REPO / "benchmarks" / "results"
    results.mkdir(parents=True, exist_ok=True)
    (results / "recording_size.md").write_text(table + "\n")
    (results / "recording_size.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
