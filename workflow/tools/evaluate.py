"""`tamaththul3d evaluate`: compare a prediction with a ground truth, both tables in the `smoothed` schema.

Rows are matched on (video_id, frame_index); frames in only one table are counted and reported, never silently
compared to something else. A mocap benchmark's ground truth converts into the smoothed schema (SMPL-X parameters
per frame; the quality columns set to "valid"), e.g. `synthetic.ground_truth_table` for the synthetic corpus.
Metric definitions: operators/metrics.py.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tamaththul3d.operators import metrics
from tamaththul3d.operators.fit.indices import SIDES

from tamaththul3d import schemas

if TYPE_CHECKING:
    from tamaththul3d.kinematics.body_model import BodyModelConfig


class EvaluationError(ValueError):
    """The two tables cannot be compared (no common frames, wrong schema, non-finite parameters)."""


def _read(path: str | Path, what: str) -> pa.Table:
    p = Path(path)
    if not p.is_file():
        raise EvaluationError(f"{what} table {p} does not exist")
    try:
        table = pq.read_table(p)
    except Exception as e:  # pyarrow raises several types for a non-parquet file
        raise EvaluationError(f"{what} table {p} is not a readable parquet file: {e}") from None
    try:
        return schemas.validate(table, "smoothed")
    except schemas.SchemaError as e:
        raise EvaluationError(f"{what} table {p} is not in the smoothed schema: {e}") from None


def match_rows(pred: pa.Table, gt: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """Row indices (pred_rows, gt_rows) of the frames present in both, in the prediction's order."""
    gt_index = {(v, int(f)): i for i, (v, f) in enumerate(zip(gt.column("video_id").to_pylist(),
                                                               gt.column("frame_index").to_numpy()))}
    pred_rows, gt_rows = [], []
    for i, (v, f) in enumerate(zip(pred.column("video_id").to_pylist(), pred.column("frame_index").to_numpy())):
        j = gt_index.get((v, int(f)))
        if j is not None:
            pred_rows.append(i)
            gt_rows.append(j)
    return np.asarray(pred_rows, np.int64), np.asarray(gt_rows, np.int64)


def evaluate_tables(pred: pa.Table, gt: pa.Table, body_model: Any, *, mesh: bool = True,
                    broken_wrist_deg: float = 45.0) -> dict[str, Any]:
    """The report for two smoothed-schema tables (see `evaluate`)."""
    pred_rows, gt_rows = match_rows(pred, gt)
    report: dict[str, Any] = {"frames_matched": int(len(pred_rows)), "frames_pred_only": pred.num_rows - len(pred_rows),
                              "frames_gt_only": gt.num_rows - len(gt_rows)}
    if len(pred_rows) == 0:
        raise EvaluationError(f"no frame of the prediction ({pred.num_rows} rows) is in the ground truth "
                              f"({gt.num_rows} rows); check that both use the same video ids and frame indices")
    p_params, g_params = metrics.table_params(pred, pred_rows), metrics.table_params(gt, gt_rows)
    for name, params in (("prediction", p_params), ("ground truth", g_params)):
        bad = [k for k, v in params.items() if not np.isfinite(v).all()]
        if bad:
            raise EvaluationError(f"the {name} holds non-finite values in {bad}")
    p_joints, g_joints = metrics.posed_joints(p_params, body_model), metrics.posed_joints(g_params, body_model)
    report["mpjpe_mm"] = float(metrics.mpjpe_mm(p_joints, g_joints).mean())
    report["pa_mpjpe_mm"] = float(metrics.pa_mpjpe_mm(p_joints, g_joints).mean())
    if mesh:
        regions = metrics.region_pa_mpvpe_mm(metrics.posed_vertices(p_params, body_model),
                                             metrics.posed_vertices(g_params, body_model), body_model.hand_vertex_ids)
        report["pa_mpvpe_mm"] = {k: float(v.mean()) for k, v in regions.items()}
    vids = pred.column("video_id").to_numpy(zero_copy_only=False)[pred_rows]
    frames = pred.column("frame_index").to_numpy()[pred_rows]
    fps = metrics.fps_of(pred)
    report["fps"] = fps
    for who, joints, table, rows in (("pred", p_joints, pred, pred_rows), ("gt", g_joints, gt, gt_rows)):
        seq = metrics.sequence_ids(vids, table.column("segment_id").to_numpy()[rows], frames)
        report[f"jitter_{who}"] = metrics.jitter(joints, seq, fps)
        report[f"rte_paper_mm_per_frame_{who}"] = metrics.rte_paper_mm_per_frame(metrics.wrists_of(joints), seq)
    twist = np.stack([pred.column(f"{s}_wrist_twist_rad").to_numpy()[pred_rows] for s in SIDES], 1)
    has_hand = np.stack([pred.column(f"{s}_hand_source").to_numpy(zero_copy_only=False)[pred_rows]
                         == "hand_estimator" for s in SIDES], 1)
    report["broken_wrist_rate"] = metrics.broken_wrist_rate(twist, has_hand, broken_wrist_deg)
    reproj = pred.column("reproj_error_px").to_numpy(zero_copy_only=False)[pred_rows].astype(np.float64)
    report["reprojection_error_px_pred"] = float(np.nanmean(reproj)) if np.isfinite(reproj).any() else math.nan
    return report


def format_report(report: dict[str, Any]) -> str:
    rows = [("frames matched / pred only / gt only",
             f"{report['frames_matched']} / {report['frames_pred_only']} / {report['frames_gt_only']}")]
    if "pa_mpvpe_mm" in report:
        r = report["pa_mpvpe_mm"]
        rows.append(("PA-MPVPE body / left hand / right hand (mm)",
                     f"{r['body']:.2f} / {r['left_hand']:.2f} / {r['right_hand']:.2f}"))
    rows += [("MPJPE (mm, pelvis-relative)", f"{report['mpjpe_mm']:.2f}"),
             ("PA-MPJPE (mm)", f"{report['pa_mpjpe_mm']:.2f}")]
    for who in ("pred", "gt"):
        j = report[f"jitter_{who}"]
        rows.append((f"jitter {who} (mm/frame^3 | m/s^3 at {report['fps']:.1f} fps)",
                     f"{j['mm_per_frame3']:.3f} | {j['m_per_s3']:.2f}"))
        rows.append((f"RTE, paper's (mean wrist displacement) {who} (mm/frame)",
                     f"{report[f'rte_paper_mm_per_frame_{who}']:.2f}"))
    rows += [("broken-wrist rate (|twist| > 45 deg)", f"{report['broken_wrist_rate']:.4f}"),
             ("2D reprojection error of the prediction (px)", f"{report['reprojection_error_px_pred']:.2f}")]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def evaluate(pred_path: str | Path, gt_path: str | Path, out: str | Path | None = None, *, body_model: Any = None,
             body_model_config: "BodyModelConfig | None" = None, mesh: bool = True,
             print_table: bool = True) -> dict[str, Any]:
    """Compare two smoothed-schema parquet files; print a table; write the report as JSON to `out` if given.

    body_model: a kinematics.body_model.BodyModel; default: `body_model_for(body_model_config)` (the official
    model if found, else the stand-in when [body_model] allow_standin).
    mesh=False skips the full-mesh PA-MPVPE (joints only, fast). Returns the report dict (NaN where undefined;
    null in the JSON).
    """
    pred, gt = _read(pred_path, "prediction"), _read(gt_path, "ground truth")
    if body_model is None:
        from tamaththul3d.kinematics.body_model import body_model_for
        body_model = body_model_for(body_model_config)
    report = evaluate_tables(pred, gt, body_model, mesh=mesh)
    report["pred"], report["gt"] = str(pred_path), str(gt_path)
    report["body_model"] = getattr(body_model, "identity", "unknown")
    if print_table:
        print(format_report(report))
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(_json_safe(report), indent=2, sort_keys=True))
    return report
