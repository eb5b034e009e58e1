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
        files = sorted(f for f in p.rglob("*.json") if f.name != "results.json") if p.is_dir() else [p]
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


def summarise(results: list[dict]) -> list[dict]:
    """Group runs by (dataset, method) in first-seen order; one row per group with formatted cells."""
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in results:
        groups[(r["dataset"], r["method"] + ("" if r.get("preset", "default") == "default" else f"[{r['preset']}]"))].append(r)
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
        errors = sorted({r["error"] for r in runs if r["status"] != "ok" and r.get("error")})
        row["note"] = "; ".join(errors)[:120]
        rows.append(row)
    return rows


def markdown_table(results: list[dict]) -> str:
    """A markdown table: one row per (dataset, method); cells are mean ± std over seeds (ok runs only)."""
    rows = summarise(results)
    headers = ["dataset", "method", "runs", "registered"] + [c[0] for c in COLUMNS]
    if any(r["note"] for r in rows):
        headers.append("note")
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(str(r[h]) for h in headers) + " |")
    return "\n".join(lines)
