"""Maps from every real source in ../shared/data/real, a simulated case through each,
and tracking on it (issue "airway maps from real data").

    python bench/real_maps.py --out out/real-maps [--frames 300] [--only NAME,...]
        [--methods navigator,breath-vl]

Per source: ``breathvl map build`` (timed; writes OUT/<name>/map/ with map.html and
build.json), ``breathvl sim case --mesh --centerline`` (seed 7), ``breathvl track
--method M`` for each method (OUT/<name>/result-<M>/) and its metrics. Writes
OUT/real_maps.json and OUT/real_maps.md (one ATE / SR / branch column group per
method). Nothing is asserted; the data is read in place and never copied.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from breathvl.airway.real_sources import map_build_arguments, real_data_dir

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
REAL = real_data_dir()


def sources() -> dict[str, list[str]]:
    """name -> the ``breathvl map build`` input arguments."""
    return map_build_arguments(REAL)


def run(cmd: list[str]) -> tuple[int, str, float]:
    t = time.perf_counter()
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    return res.returncode, (res.stdout + res.stderr).strip(), time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/real-maps"))
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--only", default="")
    ap.add_argument("--methods", default="navigator,breath-vl",
                    help="tracking methods, comma-separated")
    ap.add_argument("--fraxinus-scale", type=float, default=None,
                    help="mm per unit of the Fraxinus mesh (default: the build's suggestion)")
    args = ap.parse_args()
    if not REAL.is_dir():
        raise SystemExit(f"no real data at {REAL} (set BREATHVL_REAL_DATA)")
    only = {s for s in args.only.split(",") if s}
    methods = [m for m in args.methods.split(",") if m]
    rows: list[dict[str, Any]] = []
    for name, inputs in sources().items():
        if only and name not in only:
            continue
        d = args.out / name
        row: dict[str, Any] = {"source": name}
        build = [str(BIN / "breathvl"), "map", "build", *inputs, "--out", str(d / "map")]
        if name == "fraxinus":
            if args.fraxinus_scale is None:
                rc, text, _ = run(build)
                # the units check names the factor that brings the trachea to ~18 mm
                hint = [w for w in text.replace(";", " ").split() if w.replace(".", "").isdigit()]
                scale = next((float(w) for w in hint if 0 < float(w) < 1), None)
                if scale is None:
                    row["error"] = f"no --scale suggestion: {text[-300:]}"
                    rows.append(row)
                    continue
            else:
                scale = args.fraxinus_scale
            build += ["--scale", f"{scale:.5f}"]
            row["scale"] = scale
        rc, text, secs = run(build)
        row["build_s"] = round(secs, 1)
        if rc != 0:
            row["error"] = text.splitlines()[-1] if text else f"exit {rc}"
            rows.append(row)
            print(json.dumps(row), flush=True)
            continue
        info = json.loads((d / "map" / "build.json").read_text())
        row.update(branches=info["branches"], orientation=info["orientation"],
                   orientation_source=info["orientation_source"],
                   lobar=info["names"]["lobar"], segmental=info["names"]["segmental"],
                   main=info["names"]["main"], ambiguous=len(info["ambiguous"]),
                   ambiguous_names=[a["name"] for a in info["ambiguous"]],
                   warnings=info["warnings"])
        case = d / "case"
        rc, text, secs = run([str(BIN / "breathvl"), "sim", "case", "--seed", "7", "--frames",
                              str(args.frames), "--mesh", str(d / "map" / "airway.ply"),
                              "--centerline", str(d / "map" / "centerline.json"),
                              "--out", str(case)])
        row["sim_s"] = round(secs, 1)
        if rc != 0:
            row["error"] = "sim: " + (text.splitlines()[-1] if text else f"exit {rc}")
            rows.append(row)
            print(json.dumps(row), flush=True)
            continue
        for method in methods:
            result = d / f"result-{method}"
            rc, text, secs = run([str(BIN / "breathvl"), "track", "--case", str(case),
                                  "--method", method, "--out", str(result)])
            got: dict[str, Any] = {"track_s": round(secs, 1)}
            if rc != 0:
                got["error"] = "track: " + (text.splitlines()[-1] if text else f"exit {rc}")
            else:
                m = json.loads((result / "metrics.json").read_text())
                got.update({k: m.get(k) for k in ("ate_trans_mm", "sr5", "sr10", "branch_acc",
                                                  "frames_total", "frames_evaluated")})
            row[method] = got
        rows.append(row)
        print(json.dumps(row), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "real_maps.json").write_text(json.dumps(rows, indent=2) + "\n")
    per_method = "".join(f"| {m}: ATE mm | SR-5 | SR-10 | branch acc " for m in methods)
    lines = ["| source | branches | orientation | main | lobar | segmental | ambiguous | build s "
             + per_method + "|", "|---" * (8 + 4 * len(methods)) + "|"]

    def f(v: Any, pct: bool = False) -> str:
        if v is None:
            return "-"
        return f"{100 * v:.1f} %" if pct else (f"{v:.3f}" if isinstance(v, float) else str(v))

    for r in rows:
        if "branches" not in r:
            lines.append(f"| {r['source']} | error: {r.get('error', '')} "
                         + "|" * (7 + 4 * len(methods)))
            continue
        cells = ""
        for m in methods:
            g = r.get(m) or {}
            cells += (f"| {f(g.get('ate_trans_mm'))} | {f(g.get('sr5'), True)} | "
                      f"{f(g.get('sr10'), True)} | {f(g.get('branch_acc'))} ")
        lines.append(f"| {r['source']} | {r['branches']} | {r['orientation']} "
                     f"({r['orientation_source']}) | {r['main'][0]}/{r['main'][1]} | "
                     f"{r['lobar'][0]}/{r['lobar'][1]} | {r['segmental'][0]}/{r['segmental'][1]} "
                     f"| {r['ambiguous']} | {r['build_s']} " + cells + "|")
    (args.out / "real_maps.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
