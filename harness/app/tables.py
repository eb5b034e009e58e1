"""Comparison tables from run results (the JSON dicts of harness.app.runner): mean and spread per cell."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from harness.core.errors import HarnessError

# (column title, how to get the value from a result, number format, scale)
COLUMNS = [
    ("ATE", lambda r: r["metrics"].get("ate_rmse"), "{:.4g}"),
    ("ate_rel %", lambda r: None if r["metrics"].get("ate_rel") is None else 100 * r["metrics"]["ate_rel"], "{:.3g}"),
    ("rot err °", lambda r: r["metrics"].get("rot_err_deg"), "{:.3g}"),
    ("AUC@5", lambda r: r["metrics"].get("auc_rot_5"), "{:.3f}"),
    ("time s", lambda r: r["time_s"].get("method"), "{:.3g}"),
]


# A bench folder's own file, beside its runs' JSONs (harness.app.bench): not a run's results.
BENCH_FILES = ("results.json",)

# The sharing column: most runs that ran at once on the machine (host, or Ray node) of a row's runs.
SHARING_TITLE = "at once"


def _is_run(obj) -> bool:
    return (isinstance(obj, dict) and isinstance(obj.get("method"), str) and isinstance(obj.get("dataset"), str)
            and obj.get("status") in ("ok", "failed", "interrupted", "running")
            and isinstance(obj.get("metrics", {}), dict) and isinstance(obj.get("time_s", {}), dict))


def load_results(paths: list[str | Path], warn=None) -> list[dict]:
    """Read result JSONs (files, or folders searched recursively for run files).

    A file that is not a results JSON (unreadable, not JSON, another JSON shape) is skipped with a one-line
    warning naming it (`warn(message)`, default: stderr); the table is built from the rest. A bench's
    results.json given as a file stands for its runs. When nothing readable is left: one HarnessError line
    that names the skipped files instead of the warnings.
    """
    import sys

    skipped: list[str] = []
    results = []
    for p in map(Path, paths):
        if not p.exists():
            skipped.append(f"{p}: no such file or folder, skipped")
            continue
        files = sorted(f for f in p.rglob("*.json") if f.name not in BENCH_FILES) if p.is_dir() else [p]
        for f in files:
            try:
                obj = json.loads(f.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                skipped.append(f"{f}: not a readable results JSON ({exc.__class__.__name__}), skipped")
                continue
            if _is_run(obj):
                results.append(obj)
            elif isinstance(obj, dict) and isinstance(obj.get("runs"), list):
                runs = [r for r in obj["runs"] if _is_run(r)]
                if len(runs) < len(obj["runs"]):
                    skipped.append(f"{f}: {len(obj['runs']) - len(runs)} entries are not run results, skipped")
                results.extend(runs)
            else:
                skipped.append(f"{f}: not a harness results JSON (no method/dataset/status), skipped")
    if not results:
        detail = "; ".join(skipped[:3]) + (f"; and {len(skipped) - 3} more" if len(skipped) > 3 else "")
        raise HarnessError(detail or f"no results found in {', '.join(map(str, paths))}")
    emit = warn or (lambda msg: print(f"warning: {msg}", file=sys.stderr))
    for message in skipped:
        emit(message)
    return results


def _cell(values: list[float | None], fmt: str) -> str:
    vals = [v for v in values if v is not None and np.isfinite(v)]
    if not vals:
        return "–"
    mean = float(np.mean(vals))
    if len(vals) == 1:
        return fmt.format(mean)
    return f"{fmt.format(mean)} ± {fmt.format(float(np.std(vals)))}"


def _bench_record(r: dict) -> dict:
    record = r.get("bench")
    return record if isinstance(record, dict) else {}


def _label(r: dict) -> str:
    """A row's method column: a bench's label for the run (method[preset], a sweep's option values), else the
    method and its preset."""
    label = _bench_record(r).get("label")
    if isinstance(label, str) and label:
        return label
    return r["method"] + ("" if r.get("preset", "default") == "default" else f"[{r['preset']}]")


def _span(r: dict) -> tuple[str, float, float] | None:
    record = _bench_record(r)
    machine, start, end = record.get("machine"), record.get("started_unix"), record.get("ended_unix")
    if not isinstance(machine, str) or not all(isinstance(t, (int, float)) for t in (start, end)) or end < start:
        return None
    return machine, float(start), float(end)


def runs_at_once(results: list[dict]) -> list[int | None]:
    """For each run, the most runs (itself included) that ran at the same time on its machine while it ran; None
    for a run without a bench record (a single `harness run`, a run from before benches recorded it)."""
    spans = [_span(r) for r in results]
    out: list[int | None] = []
    for mine in spans:
        if mine is None:
            out.append(None)
            continue
        machine, start, end = mine
        others = [(s, e) for m, s, e in filter(None, spans) if m == machine and s < end and start < e]
        # concurrency only rises when a run starts: the peak is at the start of one of the overlapping runs
        points = [max(s, start) for s, _ in others]
        out.append(max(sum(1 for s, e in others if s <= p < e) for p in points))
    return out


def summarise(results: list[dict]) -> list[dict]:
    """Group runs by (dataset, method label) in first-seen order; one row per group with formatted cells."""
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    sharing: dict[int, int | None] = {id(r): n for r, n in zip(results, runs_at_once(results))}
    for r in results:
        groups[(r["dataset"], _label(r))].append(r)
    rows = []
    for (dataset, method), runs in groups.items():
        ok = [r for r in runs if r["status"] == "ok" and isinstance(r.get("n_images"), int)]
        reg = [f"{r['n_registered']}/{r['n_images']}" for r in ok]
        row = {
            "dataset": dataset,
            "method": method,
            "runs": f"{len(ok)}/{len(runs)}",
            "registered": (reg[0] if len(set(reg)) == 1 else f"{min(r['n_registered'] for r in ok)}–{max(r['n_registered'] for r in ok)}/{ok[0]['n_images']}") if ok else "–",
        }
        for title, get, fmt in COLUMNS:
            row[title] = _cell([get(r) for r in ok], fmt)
        shared = [sharing[id(r)] for r in runs if sharing[id(r)] is not None]
        row[SHARING_TITLE] = ("–" if not shared else str(shared[0]) if min(shared) == max(shared)
                              else f"{min(shared)}–{max(shared)}")
        errors = sorted({r["error"] for r in runs if r["status"] != "ok" and r.get("error")})
        row["note"] = "; ".join(errors)[:120]
        rows.append(row)
    return rows


def markdown_table(results: list[dict]) -> str:
    """A markdown table: one row per (dataset, method); cells are mean ± std over seeds (ok runs only). A bench's
    table also says how many runs ran at once on a row's machine (`at once`: times within one bench compare only
    between rows that shared their machines alike)."""
    rows = summarise(results)
    headers = ["dataset", "method", "runs", "registered"] + [c[0] for c in COLUMNS]
    if any(r[SHARING_TITLE] != "–" for r in rows):
        headers.append(SHARING_TITLE)
    if any(r["note"] for r in rows):
        headers.append("note")
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(str(r[h]) for h in headers) + " |")
    return "\n".join(lines)
