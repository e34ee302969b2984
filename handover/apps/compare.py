"""`handover compare`: two runs' top views overlaid (Fig. 4) and their key metrics.

    handover compare DIR_A DIR_B [--labels A B] [--out FILE]

Each DIR is what `handover run` writes (log.npz, metrics.json, figures/), e.g.
the `paper` and `paper_no_prediction` scenarios: the paper's Fig. 4 shows the
approach with (blue) and without (orange) the person's predicted motion in
the NMPC. Writes DIR_A/figures/fig4_compare.png (or FILE) and prints a table
of both runs' success, smallest planar distance against the guard distance,
FoV fraction and the robot's RMSE to the planner's reference.
"""

import argparse
import json
import math
import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from handover import cli
from handover.apps import figures
from handover.config import InputError
from handover.phases import Phase


class RunFolderError(InputError, FileNotFoundError):
    """A folder given to compare is not a finished `handover run` output."""


class RunOutputs(NamedTuple):
    """What `handover run` left in one folder."""

    folder: Path
    label: str
    log: dict  # the derived log (log.npz)
    metrics: dict  # metrics.json ({} if the folder has none)


def load_run(folder: str | Path, label: str | None = None) -> RunOutputs:
    """Reads DIR/log.npz and DIR/metrics.json (the latter may be missing).

    Raises:
        RunFolderError (a FileNotFoundError): naming the folder, the log it
            lacks or the series the log lacks.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise RunFolderError(f"{folder}: no such run folder (expected the --out of "
                                f"`handover run`)")
    log_path = folder / "log.npz"
    if not log_path.is_file():
        raise RunFolderError(f"{log_path}: missing; {folder} is not a finished "
                                f"`handover run` output (log.npz, metrics.json, figures/)")
    try:
        with np.load(log_path) as data:
            log = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise RunFolderError(f"{log_path}: not a readable log ({e})") from None
    for key in ("t", "x_r_true", "x_h_true"):
        if key not in log:
            raise RunFolderError(f"{log_path}: no `{key}` series (has {sorted(log)})")
    metrics_path = folder / "metrics.json"
    try:
        metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    except json.JSONDecodeError as e:
        raise RunFolderError(f"{metrics_path}: not valid JSON ({e})") from None
    return RunOutputs(folder, label or folder.resolve().name, log, metrics)


def rmse_to_reference(log: dict) -> float | None:
    """RMSE [m] of the robot's true position to node 0 of the planner's reference
    in W (`p_W_reference`) over APPROACH, the phase whose cost weighs the
    motion task (22a); None if the log has no reference or no APPROACH sample."""
    if "p_W_reference" not in log:
        return None
    ok = np.all(np.isfinite(log["p_W_reference"]), axis=1)
    if "phase" in log:
        ok &= np.round(log["phase"][:, 0]).astype(int) == int(Phase.APPROACH)
    if not ok.any():
        return None
    e = log["x_r_true"][ok, :3] - log["p_W_reference"][ok]
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


def key_metrics(run: RunOutputs) -> dict:
    """The compared numbers of one run: metrics.json's, and from the log what
    metrics.json lacks (computed as metrics.py does)."""
    m, log = run.metrics, run.log
    out = {
        "success": m.get("success"),
        "min_planar_distance_m": m.get("min_planar_distance_m"),
        "guard_distance_m": m.get("guard_distance_m"),
        "fov_fraction": m.get("fov_fraction"),
        "rmse_robot_to_reference_m": rmse_to_reference(log),
        "sim_time_s": float(log["t"][-1]) if len(log["t"]) else None,
    }
    # A folder without metrics.json (an interrupted run): what the log has.
    if out["success"] is None and "grasped" in log and len(log["grasped"]):
        out["success"] = bool(log["grasped"][-1, 0] > 0.5)
    if out["min_planar_distance_m"] is None and "d_hr" in log and len(log["d_hr"]):
        out["min_planar_distance_m"] = float(np.min(log["d_hr"]))
    if out["fov_fraction"] is None and "in_fov" in log and len(log["in_fov"]):
        out["fov_fraction"] = float(np.mean(log["in_fov"]))
    return out


def _cell(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


ROWS = (
    ("success", "success"),
    ("min planar distance [m]", "min_planar_distance_m"),
    ("guard distance d_g [m]", "guard_distance_m"),
    ("FoV fraction", "fov_fraction"),
    ("RMSE robot to reference, APPROACH [m]", "rmse_robot_to_reference_m"),
    ("sim time [s]", "sim_time_s"),
)


def metrics_table(runs: list[RunOutputs]) -> str:
    """The runs' key metrics side by side, one row a metric, one column a run."""
    values = [key_metrics(r) for r in runs]
    rows = [["", *(r.label for r in runs)]]
    for title, key in ROWS:
        rows.append([title, *(_cell(v[key]) for v in values)])
    # The guard is a bound: say whether each run kept it.
    kept = []
    for v in values:
        d, d_g = v["min_planar_distance_m"], v["guard_distance_m"]
        kept.append("n/a" if d is None or d_g is None else ("yes" if d >= d_g else "NO"))
    rows.insert(4, ["  guard kept", *kept])
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                       for i, (c, w) in enumerate(zip(row, widths))).rstrip()
             for row in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def same_person(a: dict, b: dict, tol: float = 0.01) -> bool:
    """Whether two runs' people walked the same path (within tol [m])."""
    x_a, x_b = a["x_h_true"], b["x_h_true"]
    n = min(len(x_a), len(x_b))
    return n > 0 and float(np.max(np.abs(x_a[:n, :3] - x_b[:n, :3]))) <= tol


def compare(run_a: RunOutputs, run_b: RunOutputs, path: str | Path) -> Path:
    """Draws both runs' top views on one axis (Fig. 4) and saves it to `path`.

    The person is drawn once when both runs' people walked the same path (a
    scripted person), else each run's own; each run's guard circle is drawn
    where that robot came closest.
    """
    import matplotlib.pyplot as plt  # after figures set the Agg backend
    fig, ax = plt.subplots(figsize=(7.0, 6.5))
    shared = same_person(run_a.log, run_b.log)
    for i, run in enumerate((run_a, run_b)):
        figures.draw_run_topview(
            ax, run.log, label=run.label, color=figures.TOPVIEW_COLORS[i],
            reference=(i == 0), person=(i == 0 or not shared),
            person_color=figures.PERSON_COLORS[i],
            person_label="person (both runs)" if shared else None,
            guard_distance=run.metrics.get("guard_distance_m"))
    return figures.finish_topview(
        ax, path, f"top view: {run_a.label} vs {run_b.label} "
                  "(square: start, triangle: end)")


def add_arguments(parser: argparse.ArgumentParser):
    parser.add_argument("dir_a", metavar="DIR_A", help="a `handover run` output folder")
    parser.add_argument("dir_b", metavar="DIR_B", help="another one")
    parser.add_argument("--labels", nargs=2, metavar=("A", "B"), default=None,
                        help="the runs' names in the figure and the table "
                             "(default: the folders' names)")
    parser.add_argument("--out", default=None,
                        help="the PNG to write (default: DIR_A/figures/fig4_compare.png)")


def main(args) -> int:
    labels = args.labels or (None, None)
    run_a = load_run(args.dir_a, labels[0])  # an InputError ends the command (__main__)
    run_b = load_run(args.dir_b, labels[1])
    if args.labels is None and run_a.label == run_b.label:
        # Two folders of the same name: tell them apart by their paths.
        run_a = run_a._replace(label=str(run_a.folder))
        run_b = run_b._replace(label=str(run_b.folder))
    out = Path(args.out) if args.out else run_a.folder / "figures" / "fig4_compare.png"
    cli.check_output_folder(out.parent, "--out")
    print(metrics_table([run_a, run_b]))
    print(f"wrote {compare(run_a, run_b, out)}")
    return 0
