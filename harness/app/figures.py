"""Figures of runs and benches for papers and CI (matplotlib, Agg backend: no display needed).

Per run (from its results JSON and the .npz beside it):
    <run_id>-trajectory.png   camera centres from above, from behind the cameras and from the side: the reference
                              (grey) and the estimate Sim(3)-aligned onto it (align_sim3, the alignment of
                              ate_rel), a red segment from each reference centre to its estimate
    <run_id>-errors.png       per image: centre error (reference units) and rotation error (degrees) after the
                              alignment; unregistered images are marked
    <run_id>-curves.png       runs with pose-error curves along `step` (the NeRF family: results["evaluation"]
                              ["curves"]): rotation and translation error, and the training PSNR along step (read
                              from the recording's metrics/psnr_train)
Per bench (its results.json):
    summary.png               ate_rel per dataset and method (log scale, mean over seeds, the spread as an error
                              bar) and AUC@5 (rotation), beside the bench's table.md

"Above" and "the side" are taken from the reference cameras: up is their mean image-up direction, forward their
mean viewing direction (horizontal part), as in the recording's comparison view (harness.app.recording.view_eye).
Trajectory lines join the centres only for sequences (harness.app.recording.ORDERED_FORMATS).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from harness.core.errors import HarnessError

GREY = "#8c8c8c"


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise HarnessError("figures need matplotlib (a dependency of pose-harness: pip install -e .)") from None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _log_axis(ax) -> None:
    """A log-scale y axis labelled in plain numbers (0.5, 1, 2, 5, ...) instead of powers of ten."""
    from matplotlib import ticker

    ax.set_yscale("log")
    plain = ticker.FuncFormatter(lambda v, _: f"{v:g}")
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_formatter(ticker.FuncFormatter(
        lambda v, _: f"{v:g}" if v > 0 and round(v / 10 ** np.floor(np.log10(v))) in (2, 5) else ""))


def _rgb(color: tuple[int, int, int]) -> tuple[float, float, float]:
    return tuple(c / 255.0 for c in color)


def scene_axes(ref_world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(side, forward, up) unit vectors of the capture (see the module docstring) from reference poses (N, 4, 4)."""
    poses = np.asarray(ref_world_from_cam, dtype=np.float64)
    poses = poses[np.isfinite(poses).reshape(len(poses), -1).all(axis=1)]
    up = -poses[:, :3, 1].mean(axis=0)
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-6 else np.array([0.0, -1.0, 0.0])
    forward = poses[:, :3, 2].mean(axis=0)
    forward = forward - up * float(forward @ up)
    if np.linalg.norm(forward) < 1e-6:
        forward = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    forward /= np.linalg.norm(forward)
    return np.cross(forward, up), forward, up


def load_run(json_path: Path) -> tuple[dict, dict]:
    """(results, arrays) of a run: its JSON and its .npz (world_from_cam, registered, ref_world_from_cam, ...)."""
    json_path = Path(json_path)
    try:
        results = json.loads(json_path.read_text())
    except (OSError, ValueError) as exc:
        raise HarnessError(f"{json_path}: not a readable results JSON ({exc})") from None
    npz = Path(results.get("poses") or json_path.with_suffix(".npz"))
    if not npz.is_file():
        npz = json_path.with_suffix(".npz")
    try:
        with np.load(npz) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise HarnessError(f"{npz}: not a readable poses file ({exc})") from None
    return results, arrays


def aligned_estimate(arrays: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(reference centres (N, 3), aligned estimated centres (N, 3), rotation errors (N,) degrees) with NaN where an
    image is unregistered; None without reference poses or with fewer than 3 registered images."""
    from harness.core.geometry import apply_sim3_to_poses, rotation_angle_between
    from harness.core.metrics import align_sim3

    ref = arrays.get("ref_world_from_cam")
    if ref is None:
        return None
    est = np.asarray(arrays["world_from_cam"], np.float64)
    reg = np.asarray(arrays["registered"], bool) & np.isfinite(est).reshape(len(est), -1).all(axis=1)
    if reg.sum() < 3:
        return None
    aligned = apply_sim3_to_poses(np.where(np.isfinite(est), est, 0.0), *align_sim3(est, ref, reg))
    est_c = np.where(reg[:, None], aligned[:, :3, 3], np.nan)
    rot = np.full(len(est), np.nan)
    rot[reg] = np.degrees(rotation_angle_between(aligned[reg, :3, :3], ref[reg, :3, :3]))
    return ref[:, :3, 3], est_c, rot


def trajectory_figure(results: dict, arrays: dict, out: Path) -> Path:
    """Top and side views of the reference and the aligned estimate (see the module docstring)."""
    from harness.app.recording import ORDERED_FORMATS, method_color

    data = aligned_estimate(arrays)
    if data is None:
        raise HarnessError(f"{results.get('run_id')}: no reference poses or fewer than 3 registered images: "
                           "no trajectory to compare")
    ref_c, est_c, _ = data
    side, forward, up = scene_axes(arrays["ref_world_from_cam"])
    ordered = (results.get("reference") or {}).get("format") in ORDERED_FORMATS
    color = _rgb(method_color(str(results["method"])))
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8))
    views = [(side, forward, "from above", "side", "forward"), (side, up, "from behind the cameras", "side", "up"),
             (forward, up, "from the side", "forward", "up")]
    for ax, (a, b, title, xlabel, ylabel) in zip(axes, views):
        r = np.stack([ref_c @ a, ref_c @ b], axis=1)
        e = np.stack([est_c @ a, est_c @ b], axis=1)
        for (x0, y0), (x1, y1) in zip(r, e):
            if np.isfinite([x1, y1]).all():
                ax.plot([x0, x1], [y0, y1], color="#d62728", lw=0.8, alpha=0.7)
        style = "-o" if ordered else "o"
        ax.plot(r[:, 0], r[:, 1], style, color=GREY, ms=4, lw=1.0, label="reference")
        ax.plot(e[:, 0], e[:, 1], style, color=color, ms=3, lw=1.0, label=f"{results['method']} (aligned)")
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    fig.suptitle(_title(results))
    return _save(fig, out)


def errors_figure(results: dict, arrays: dict, out: Path) -> Path:
    """Centre and rotation error per image after the alignment; unregistered images marked with x."""
    from harness.app.recording import method_color

    data = aligned_estimate(arrays)
    if data is None:
        raise HarnessError(f"{results.get('run_id')}: no reference poses or fewer than 3 registered images: "
                           "no per-image errors")
    ref_c, est_c, rot = data
    centre_err = np.linalg.norm(est_c - ref_c, axis=1)
    index = np.arange(len(ref_c))
    missing = ~np.isfinite(centre_err)
    color = _rgb(method_color(str(results["method"])))
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    for ax, values, label in [(axes[0], centre_err, "centre error (reference units)"),
                              (axes[1], rot, "rotation error (degrees)")]:
        ax.bar(index, np.where(missing, 0.0, values), color=color, width=0.8)
        if missing.any():
            ax.plot(index[missing], np.zeros(missing.sum()), "x", color="#d62728", label="not registered")
            ax.legend(loc="best", fontsize=8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
    axes[1].set_xlabel("image index")
    from matplotlib.ticker import MaxNLocator

    axes[1].xaxis.set_major_locator(MaxNLocator(integer=True))
    metrics = results.get("metrics") or {}
    notes = [f"{k}={metrics[k]:.3g}" for k in ("ate_rel", "rot_err_deg", "auc_rot_5") if metrics.get(k) is not None]
    fig.suptitle(_title(results) + (" — " + ", ".join(notes) if notes else ""))
    return _save(fig, out)


def read_scalars(recording: Path, entity: str, timeline: str = "step") -> tuple[np.ndarray, np.ndarray]:
    """(times, values) of a Scalars entity along `timeline` in a .rrd (float32 precision), sorted by time."""
    import warnings

    from rerun.chunk import RrdReader

    times, values = [], []
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")
        for chunk in RrdReader(str(recording)).stream():
            if chunk.entity_path.lstrip("/") != entity or timeline not in chunk.timeline_names:
                continue
            batch = chunk.to_record_batch()
            names = batch.schema.names
            column = next((n for n in names if n.endswith("scalars")), None)
            if column is None or timeline not in names:
                continue
            for t, v in zip(batch.column(names.index(timeline)).to_pylist(),
                            batch.column(names.index(column)).to_pylist()):
                if t is not None and v:
                    times.append(int(t))
                    values.append(float(np.ravel(v)[0]))
    order = np.argsort(times, kind="stable")
    return np.asarray(times)[order], np.asarray(values)[order]


def curves_figure(results: dict, out: Path) -> Path | None:
    """Pose errors along step (the probe's curves) and the training PSNR (the recording's metrics/psnr_train);
    None when the run has no curve along step."""
    curves = (results.get("evaluation") or {}).get("curves") or {}
    if not curves:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    panels = [("barf", "barf_rot_deg", "rotation error (deg)"), ("barf", "barf_trans_x100", "translation error x100"),
              ("ate", "rot_err_deg", "rotation error (deg)"), ("ate", "ate_rel", "ate_rel")]
    used = 0
    for protocol, key, label in panels:
        curve = curves.get(protocol) or {}
        if key not in curve or used >= 2:
            continue
        steps = np.array([np.nan if s is None else s for s in curve["step"]], dtype=np.float64)
        vals = np.array([np.nan if v is None else v for v in curve[key]], dtype=np.float64)
        axes[used].plot(steps, vals, "-", color="#1f77b4")
        if np.nanmin(vals) > 0:
            _log_axis(axes[used])
        axes[used].set_xlabel("step")
        axes[used].set_ylabel(label)
        axes[used].grid(alpha=0.3, which="both")
        used += 1
    recording = Path(results.get("recording") or "")
    entity = "metrics/psnr_train"
    steps, psnr = (read_scalars(recording, entity) if recording.is_file() else (np.array([]), np.array([])))
    if not len(psnr) and recording.is_file():  # a bench run: metrics/<method>/psnr_train
        steps, psnr = read_scalars(recording, f"metrics/{results['method']}/psnr_train")
    ax = axes[2]
    if len(psnr):
        ax.plot(steps, psnr, "-", color="#2ca02c", label="train")
    test = ((results.get("evaluation") or {}).get("psnr_test") or {}).get("psnr")
    if test is not None:
        ax.axhline(test, color="#d62728", ls="--", label=f"test {test:.2f} dB (end)")
    ax.set_xlabel("step")
    ax.set_ylabel("PSNR (dB)")
    ax.grid(alpha=0.3)
    if len(psnr) or test is not None:
        ax.legend(loc="best", fontsize=8)
    for k in range(used, 2):
        axes[k].set_visible(False)
    fig.suptitle(_title(results))
    return _save(fig, out)


def run_figures(json_path: Path, out_dir: Path | None = None) -> list[Path]:
    """Every figure of one run (see the module docstring) into out_dir (default: beside the JSON)."""
    json_path = Path(json_path)
    results, arrays = load_run(json_path)
    out_dir = Path(out_dir) if out_dir is not None else json_path.parent
    stem = str(results.get("run_id") or json_path.stem)
    written = []
    if aligned_estimate(arrays) is not None:
        written.append(trajectory_figure(results, arrays, out_dir / f"{stem}-trajectory.png"))
        written.append(errors_figure(results, arrays, out_dir / f"{stem}-errors.png"))
    curves = curves_figure(results, out_dir / f"{stem}-curves.png")
    if curves is not None:
        written.append(curves)
    if not written:
        raise HarnessError(f"{json_path}: nothing to plot (no reference poses, fewer than 3 registered images, "
                           "no curves along step)")
    return written


def bench_summary(results_json: Path, out: Path | None = None) -> Path:
    """summary.png of a bench: ate_rel per dataset and method (log scale) and AUC@5, mean ± std over seeds."""
    from harness.app.recording import method_color

    results_json = Path(results_json)
    try:
        runs = json.loads(results_json.read_text())["runs"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise HarnessError(f"{results_json}: not a bench's results ({exc})") from None
    datasets = list(dict.fromkeys(r["dataset"] for r in runs))
    methods = list(dict.fromkeys(r["method"] for r in runs))
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(max(8.0, 2.2 * len(datasets) + 4), 4.8))
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(datasets))
    for m, method in enumerate(methods):
        for ax, key in zip(axes, ("ate_rel", "auc_rot_5")):
            means, spreads, failed = [], [], []
            for dataset in datasets:
                vals = [r["metrics"].get(key) for r in runs if r["dataset"] == dataset and r["method"] == method
                        and r["status"] == "ok" and (r.get("metrics") or {}).get(key) is not None]
                means.append(float(np.mean(vals)) if vals else np.nan)
                spreads.append(float(np.std(vals)) if len(vals) > 1 else 0.0)
                failed.append(not vals)
            pos = x - 0.4 + width * (m + 0.5)
            ax.bar(pos, np.nan_to_num(means, nan=0.0), width, yerr=spreads, color=_rgb(method_color(method)),
                   label=method, capsize=2)
            for p, f in zip(pos, failed):
                if f:
                    ax.text(p, 0.5, "×", transform=ax.get_xaxis_transform(), ha="center", color="#d62728")
    _log_axis(axes[0])
    axes[0].set_ylabel("ate_rel (ATE / camera spread, log)")
    axes[1].set_ylabel("AUC@5 (rotation)")
    axes[1].set_ylim(0, 1.02)
    for ax in axes:
        ax.set_xticks(x)
        ax.set_xticklabels(datasets, rotation=20, ha="right")
        ax.grid(alpha=0.3, axis="y", which="both")
    axes[1].legend(loc="best", fontsize=8)
    missing = any(not any(r["status"] == "ok" and r["dataset"] == d and r["method"] == m for r in runs)
                  for d in datasets for m in methods)
    fig.suptitle(results_json.parent.name + (": × = no successful run" if missing else ""))
    return _save(fig, Path(out) if out is not None else results_json.parent / "summary.png")


def _title(results: dict) -> str:
    preset = results.get("preset", "default")
    return f"{results['method']}{'' if preset == 'default' else f'[{preset}]'} on {results['dataset']}"


def _save(fig, out: Path) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    _pyplot().close(fig)
    return out
