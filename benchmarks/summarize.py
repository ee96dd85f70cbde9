"""Render docs/benchmarks.md from the runner's JSON (benchmarks/run.py).

    .venv/bin/python benchmarks/summarize.py benchmarks/results/DIR/*.json --out docs/benchmarks.md
                     [--baseline BASELINE.json ...] [--title TEXT]

One table per metric over the scenes (median error, recalls, seconds per query and per
stage, mapping), each with the machine it was measured on and the command that produced
it. Prints the README's results table (accuracy, seconds per query, build time) to stdout.

A baseline (another localizer's figures on the same scenes, optional) is a JSON file:

    {"name": "hloc (SIFT)", "machine": "...", "command": "...",
     "scenes": {"tum_fr3_cabinet": {"median_cm": 1.21, "median_deg": 0.42,
                                    "localized": 14, "queries": 14}}}

(``localized`` and ``queries`` optional); it is shown beside the variants, per scene.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

VARIANTS = ("coarse", "base", "fine")
#: recall keys of REPORT.json, in the order the tables show them
RECALLS = ("10cm_5deg", "5cm_5deg", "2cm_2deg", "1cm_1deg")
STAGES = ("features", "matching", "pnp", "render", "refine", "total")


def load_results(paths: list[Path]) -> list[dict]:
    """Every runner record in ``paths`` (files, or folders of ``*.json``), in scene order given."""
    records = []
    for p in paths:
        files = sorted(p.glob("*.json")) if p.is_dir() else [p]
        for f in files:
            rec = json.loads(f.read_text())
            if "variants" not in rec or "machine" not in rec:
                raise SystemExit(f"error: {f}: not a benchmarks/run.py result")
            records.append(rec)
    if not records:
        raise SystemExit("error: no results given")
    return records


def load_baseline(path: Path) -> dict:
    data = json.loads(path.read_text())
    if not isinstance(data.get("scenes"), dict):
        raise SystemExit(f"error: {path}: a baseline needs a 'scenes' object (see benchmarks/summarize.py)")
    data.setdefault("name", path.stem)
    return data


def _num(x: float, digits: int) -> str:
    if x is None:
        return ""
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:.{digits}f}"


def _digits(cm: float) -> int:
    """Decimals of a centimetre figure: three below 1 cm, two above."""
    return 3 if cm is not None and not math.isinf(cm) and cm < 1 else 2


def _pose(cm, deg) -> str:
    return f"{_num(cm, _digits(cm))} / {_num(deg, 3)}" if cm is not None else ""


def _machine_line(m: dict) -> str:
    gpu = f", GPU {m['gpu']}" if m.get("gpu") else ""
    flags = f" ({', '.join(m['cpu_flags'])})" if m.get("cpu_flags") else ""
    commit = (m.get("git_commit") or "unknown")[:12] + (" with local changes" if m.get("git_dirty") else "")
    return (f"{m['cpu']}{flags}, {m['cores']} cores, torch {m['torch']} with {m['torch_threads']} threads"
            f"{gpu}; gsplatloc {m.get('gsplatloc', '?')}, commit {commit}")


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def _label(rec: dict) -> str:
    q = next(iter(rec["variants"].values()))["queries"]
    return f"{rec['scene']} ({q} queries)"


def _variants(records: list[dict]) -> list[str]:
    present = {v for r in records for v in r["variants"]}
    return [v for v in VARIANTS if v in present]


def accuracy_table(records: list[dict], baselines: list[dict]) -> list[str]:
    """Median translation cm / rotation deg per scene and variant, baselines beside them."""
    vs = _variants(records)
    header = ["scene", *[v.capitalize() for v in vs], *[b["name"] for b in baselines]]
    rows = []
    for r in records:
        row = [_label(r)]
        for v in vs:
            b = r["variants"].get(v)
            cell = _pose(b["median_cm"], b["median_deg"]) if b else ""
            if b and b["localized"] < b["queries"]:
                cell += f" ({b['localized']}/{b['queries']})"
            row.append(cell)
        for base in baselines:
            s = base["scenes"].get(r["scene"], {})
            cell = _pose(s.get("median_cm"), s.get("median_deg"))
            if "localized" in s and "queries" in s and s["localized"] < s["queries"]:
                cell += f" ({s['localized']}/{s['queries']})"
            row.append(cell)
        rows.append(row)
    return _table(header, rows)


def readme_table(records: list[dict], baselines: list[dict]) -> list[str]:
    """The README's results table: the accuracy per variant, the seconds per query of each
    variant (Coarse / Base / Fine) and the build time."""
    lines = accuracy_table(records, baselines)
    vs = _variants(records)
    lines[0] = lines[0][:-1] + "| s per query | build |"
    lines[1] += "---|---|"
    for k, r in enumerate(records):
        secs = " / ".join(_num(r["variants"][v]["time_s"].get("total"), 2) for v in vs if v in r["variants"])
        build = f"{r['build_s']:.0f} s" if r.get("build_s") else ""
        lines[2 + k] = lines[2 + k][:-1] + f"| {secs} | {build} |"
    return lines


def recall_table(records: list[dict]) -> list[str]:
    """Per scene and variant: localized, and the share under each recall threshold."""
    header = ["scene", "variant", "localized", *[k.replace("_", " / ").replace("cm", " cm").replace("deg", " deg")
                                                 for k in RECALLS]]
    rows = []
    for r in records:
        for v in _variants([r]):
            b = r["variants"][v]
            rows.append([_label(r), v, f"{b['localized']}/{b['queries']}",
                         *[f"{100 * b['recall'].get(k, float('nan')):.0f} %" for k in RECALLS]])
    return _table(header, rows)


def time_table(records: list[dict]) -> list[str]:
    """Median seconds per query and stage, per scene and variant."""
    rows = []
    for r in records:
        for v in _variants([r]):
            t = r["variants"][v]["time_s"]
            rows.append([_label(r), v, *[_num(t.get(s), 3) for s in STAGES]])
    return _table(["scene", "variant", *STAGES], rows)


def mapping_table(records: list[dict]) -> list[str]:
    """Per scene: build time, Gaussians, landmarks, map size, query-view PSNR."""
    rows = []
    for r in records:
        m = r.get("map_figures", {})
        q = m.get("query", {})
        tr = m.get("training", {})
        build = f"{r['build_s']:.0f} s" if r.get("build_s") else "(existing map)"
        psnr = q.get("psnr_aligned", q.get("psnr"))
        rows.append([r["scene"], str(tr.get("iterations", "")), build, f"{m.get('num_gaussians') or 0:,}",
                     f"{m.get('num_landmarks') or 0:,}", f"{m.get('map_mb', '')} MB",
                     f"{psnr:.2f} dB" if psnr is not None else ""])
    return _table(["scene", "iterations", "build", "Gaussians", "landmarks", "map.ply", "query-view PSNR"], rows)


def _folders(records: list[dict]) -> list[tuple[str, str]]:
    """(path, placeholder) pairs that make the recorded commands machine-independent: the
    runner's work folder as WORK, the folders holding the scenes as DATA."""
    work = {str(Path(r["map"]).parent.parent) for r in records if r.get("map")}
    data = {str(Path(r["scene_path"]).parent) for r in records if r.get("scene_path")}
    data = {d for d in data if not any(d == w or d.startswith(w + "/") for w in work)}
    pairs = [(w, "WORK") for w in work] + [(d, "DATA") for d in data]
    return sorted(pairs, key=lambda p: -len(p[0]))


def _anonymize(text: str, folders: list[tuple[str, str]]) -> str:
    for path, name in folders:
        text = text.replace(path, name)
    return text


def _provenance(records: list[dict], baselines: list[dict]) -> list[str]:
    folders = _folders(records)
    machines, runners = [], []
    for r in records:
        line = _machine_line(r["machine"])
        if line not in machines:
            machines.append(line)
        runner = _anonymize(r.get("runner") or "", folders)
        if runner and runner not in runners:
            runners.append(runner)
    lines = ["**Machine**: " + "; ".join(machines) + ".", "",
             "**Command**: " + "; ".join(f"`.venv/bin/python {c}`" for c in runners) + ", then "
             "`.venv/bin/python benchmarks/summarize.py RESULTS/*.json --out docs/benchmarks.md` (DATA: the folder "
             "holding the scenes; WORK: the runner's work folder). Per scene:", ""]
    for r in records:
        build, evaluate = (_anonymize(r["commands"].get(k, ""), folders) for k in ("build", "evaluate"))
        lines.append(f"* {r['scene']} ({r.get('date', '')}): `{build}`, then `{evaluate}`")
    for b in baselines:
        extra = "; ".join(x for x in (b.get("machine", ""), f"`{b['command']}`" if b.get("command") else "") if x)
        lines.append(f"* baseline {b['name']}" + (f": {extra}" if extra else ""))
    return lines


def render(records: list[dict], baselines: list[dict], title: str) -> str:
    """docs/benchmarks.md as one string."""
    out = [f"# {title}", "",
           "Generated by `benchmarks/summarize.py` from the JSON that `benchmarks/run.py` writes; do not edit by hand "
           "(re-run both, see [benchmarks/README.md](../benchmarks/README.md)). Errors are medians over all "
           "queries of a scene (a query not localized counts as infinite), camera-centre translation in cm "
           "(scene units x 100) / rotation in degrees ([conventions](conventions.md#pose-errors-and-recall)).", ""]
    out += _provenance(records, baselines)
    out += ["", "## Accuracy", "", "Median translation cm / rotation deg (localized / queries where not all).", ""]
    out += accuracy_table(records, baselines)
    out += ["", "## Recall", "", "Share of all queries under both thresholds.", ""]
    out += recall_table(records)
    out += ["", "## Time per query", "",
            "Median seconds per query and stage ([report.md](report.md)); with `--variant all` the three variants "
            "share the keypoints and the coarse stage, and each counts them in full.", ""]
    out += time_table(records)
    out += ["", "## Mapping", "", "`gsplatloc build-map`'s wall time, the map's size and the query views' PSNR "
            "(after a per-channel gain and bias fit, from `map.json`).", ""]
    out += mapping_table(records)
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", type=Path, nargs="+", help="runner JSON files, or folders of them")
    ap.add_argument("--out", type=Path, default=None, help="markdown file to write (default: stdout only)")
    ap.add_argument("--baseline", type=Path, action="append", default=[], help="a baseline's JSON (repeatable)")
    ap.add_argument("--title", default="Benchmarks", help="the page's title")
    args = ap.parse_args(argv)
    records = load_results(args.results)
    baselines = [load_baseline(p) for p in args.baseline]
    print("\n".join(readme_table(records, baselines)))
    if args.out:
        args.out.write_text(render(records, baselines, args.title))
        print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
