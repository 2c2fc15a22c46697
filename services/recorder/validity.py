"""Episode validity report: is each recorded demonstration fit for training?

``python -m services.recorder.validity FILE... [--json] [--max-gap-s 0.3]``, or
:func:`check_files` / :func:`check_episode` from Python.

Per episode (the parts of one episode are joined by their ``bifrost.episode`` metadata):

- **tracking gaps**: holes in the keypoint stream (``stamp_ns`` steps longer than
  ``gap_s``) and frames with an invalid keypoint (the tracker lost it);
- **keypoint jumps**: a keypoint moving further in one frame than its physical speed
  bound allows (``|Δp| > v_max · Δt + jump_tol_m``), the signature of a tracking glitch;
- **SKR residuals**: ``Reference.residual_m``: how far the retargeted robot's keypoints
  are from the targets, and frames where the IK did not converge;
- **joint-limit margins**: ``Reference.joint_pos`` against ``common.g1.POS_LOWER/UPPER``;
  frames with a joint within ``limit_margin_rad`` of a limit (SKR clamps there when the
  human goes beyond the robot's range);
- **foot sliding in support**: a foot keypoint low (within ``support_height_m`` of the
  floor, the episode's low foot height) and slow (horizontal speed under
  ``support_speed_m_s``) is in support; its horizontal drift over one support phase
  should be near zero.

An episode is valid when none of the bounds is exceeded; otherwise its reasons say
which and by how much. Grouped by (operator, task), the report counts valid
demonstrations per 10 minutes of collection as the paper's Table I does: valid episodes
over the wall time from the first episode's start to the last one's end (resets between
episodes included), scaled to 600 s, and the valid episodes that ended within the
group's first 10 minutes.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
import tyro
from tqdm import tqdm

from common.errors import MessageError
from common.g1 import JOINT_NAMES, POS_LOWER, POS_UPPER, Keypoint, layout
from common.messages import KeypointFrame, Reference, decode
from services.recorder.reader import read_recording

__all__ = [
    "EpisodeReport",
    "GroupReport",
    "ValidityConfig",
    "ValidityReport",
    "check_episode",
    "check_files",
    "main",
]

TABLE_WINDOW_S = 600.0  # Table I: valid trajectories within 10 minutes

#: Speed bounds [m/s] per keypoint: well above a person's (a hand throwing a ball peaks
#: near 8 m/s, a swing foot in brisk walking near 5 m/s, the pelvis near 2 m/s).
DEFAULT_SPEED_BOUNDS = {
    Keypoint.PELVIS.value: 3.0,
    Keypoint.LEFT_FOOT.value: 7.0,
    Keypoint.RIGHT_FOOT.value: 7.0,
    Keypoint.LEFT_TCP.value: 12.0,
    Keypoint.RIGHT_TCP.value: 12.0,
    Keypoint.LEFT_KNEE.value: 7.0,
    Keypoint.RIGHT_KNEE.value: 7.0,
}


@dataclass(frozen=True)
class ValidityConfig:
    """Bounds of a valid demonstration.

    Attributes:
        files: Recordings to check (parts of one episode are joined).
        gap_s: A step between keypoint frames longer than this counts as a gap [s].
        max_gap_s: Longest tolerated gap (invalid-keypoint runs included) [s].
        max_invalid_fraction: Tolerated fraction of frames with an invalid keypoint.
        speed_bounds_m_s: Physical speed bound per keypoint name [m/s].
        jump_tol_m: Added to the speed bound times Δt (tracker noise) [m].
        max_jumps: Tolerated keypoint jumps per episode.
        residual_bound_m: A reference frame whose worst keypoint residual exceeds this is
            a bad SKR frame [m].
        max_residual_fraction: Tolerated fraction of bad SKR frames (unconverged included).
        limit_margin_rad: A joint closer than this to a limit is "at the limit" [rad].
        max_limit_fraction: Tolerated fraction of reference frames with a joint at a limit.
        support_height_m: A foot within this of the floor can be in support [m].
        support_speed_m_s: ... and is when its horizontal speed is under this [m/s].
        min_support_s: Shorter low-and-slow runs are not support phases [s].
        max_slide_m: Tolerated horizontal drift of a foot over one support phase [m].
        min_duration_s: Shorter episodes are invalid [s].
        require_reference: Episodes without SKR references are invalid (collection mode
            records them); otherwise their checks are skipped.
        json: Print the report as JSON instead of a table.
    """

    files: tyro.conf.Positional[tuple[str, ...]] = ()
    gap_s: float = 0.1
    max_gap_s: float = 0.3
    max_invalid_fraction: float = 0.05
    speed_bounds_m_s: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_SPEED_BOUNDS))
    jump_tol_m: float = 0.02
    max_jumps: int = 0
    residual_bound_m: float = 0.05
    max_residual_fraction: float = 0.05
    limit_margin_rad: float = 0.02
    max_limit_fraction: float = 0.10
    support_height_m: float = 0.03
    support_speed_m_s: float = 0.15
    min_support_s: float = 0.2
    max_slide_m: float = 0.05
    min_duration_s: float = 1.0
    require_reference: bool = True
    json: bool = False


@dataclass
class EpisodeReport:
    """Checks of one episode; ``valid`` is ``not reasons``."""

    episode: str
    task: str
    operator: str
    layout: str
    files: list[str]
    start_ns: int
    end_ns: int
    duration_s: float
    keypoint_frames: int
    reference_frames: int
    tracking: dict
    jumps: dict
    skr: dict
    joint_limits: dict
    foot_sliding: dict
    reasons: list[str] = field(default_factory=list)

    @property
    def valid(self) -> bool:
        return not self.reasons

    def as_dict(self) -> dict:
        return {**dataclasses.asdict(self), "valid": self.valid}


@dataclass
class GroupReport:
    """Table I figures of one (operator, task) group."""

    operator: str
    task: str
    episodes: int
    valid: int
    span_s: float
    valid_per_10min: float
    valid_in_first_10min: int


@dataclass
class ValidityReport:
    episodes: list[EpisodeReport]
    groups: list[GroupReport]

    def as_dict(self) -> dict:
        return {
            "episodes": [e.as_dict() for e in self.episodes],
            "groups": [dataclasses.asdict(g) for g in self.groups],
            "valid": sum(e.valid for e in self.episodes),
            "total": len(self.episodes),
        }


# ---------------------------------------------------------------------------- checks


def _runs(mask: npt.ArrayLike) -> list[tuple[int, int]]:
    """[start, end) index runs where ``mask`` is True."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    rises, falls = np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()
    return list(zip(rises, falls, strict=True))


def _tracking(t: np.ndarray, valid: np.ndarray, cfg: ValidityConfig) -> dict:
    dt = np.diff(t)
    gaps = [float(g) for g in dt[dt > cfg.gap_s]]
    all_valid = valid.all(axis=1) if len(valid) else np.zeros(0, bool)
    invalid_runs = []
    for a, b in _runs(~all_valid):
        # A run of invalid frames is a gap from the last good frame to the next good one.
        t0 = t[a - 1] if a > 0 else t[a]
        t1 = t[b] if b < len(t) else t[b - 1]
        invalid_runs.append(float(t1 - t0))
    longest = max(gaps + invalid_runs, default=0.0)
    return {
        "gaps": len(gaps),
        "longest_gap_s": round(longest, 4),
        "invalid_frames": int((~all_valid).sum()),
        "invalid_fraction": round(float((~all_valid).mean()) if len(t) else 0.0, 5),
        "invalid_by_keypoint": {},
    }


def _jumps(
    t: np.ndarray, pos: np.ndarray, valid: np.ndarray, names: list[str], cfg: ValidityConfig
) -> dict:
    out: dict = {"count": 0, "by_keypoint": {}, "worst": None}
    if len(t) < 2:
        return out
    dt = np.diff(t)[:, None]
    step = np.linalg.norm(np.diff(pos, axis=0), axis=2)  # (N-1, K)
    both = valid[1:] & valid[:-1]
    bound = (
        np.array([cfg.speed_bounds_m_s.get(n, 10.0) for n in names])[None, :] * dt + cfg.jump_tol_m
    )
    jump = both & (step > bound)
    out["count"] = int(jump.sum())
    for k, n in enumerate(names):
        if jump[:, k].any():
            out["by_keypoint"][n] = int(jump[:, k].sum())
    if out["count"]:
        i, k = np.unravel_index(np.argmax(np.where(jump, step - bound, -np.inf)), jump.shape)
        out["worst"] = {
            "keypoint": names[k],
            "at_s": round(float(t[i + 1] - t[0]), 3),
            "step_m": round(float(step[i, k]), 4),
            "bound_m": round(float(bound[i, k]), 4),
        }
    return out


def _skr(residual: np.ndarray, converged: np.ndarray, cfg: ValidityConfig) -> dict:
    if not len(residual):
        return {"frames": 0}
    worst = residual.max(axis=1)
    bad = (worst > cfg.residual_bound_m) | ~converged
    return {
        "frames": int(len(worst)),
        "residual_m_p50": round(float(np.percentile(worst, 50)), 5),
        "residual_m_p95": round(float(np.percentile(worst, 95)), 5),
        "residual_m_max": round(float(worst.max()), 5),
        "unconverged": int((~converged).sum()),
        "bad_fraction": round(float(bad.mean()), 5),
    }


def _limits(joints: np.ndarray, cfg: ValidityConfig) -> dict:
    if not len(joints):
        return {"frames": 0}
    margin = np.minimum(
        joints - POS_LOWER, POS_UPPER - joints
    )  # (N, 29) [rad]; < 0 beyond the limit
    per_joint = margin.min(axis=0)
    at_limit = margin < cfg.limit_margin_rad
    worst = np.argsort(per_joint)[:3]
    return {
        "frames": int(len(joints)),
        "min_margin_rad": round(float(per_joint.min()), 5),
        "worst_joints": {JOINT_NAMES[j]: round(float(per_joint[j]), 5) for j in worst},
        "at_limit_fraction": round(float(at_limit.any(axis=1).mean()), 5),
        "at_limit_by_joint": {
            JOINT_NAMES[j]: round(float(at_limit[:, j].mean()), 5)
            for j in np.flatnonzero(at_limit.any(axis=0))
        },
        "beyond_limit_frames": int((margin < 0).any(axis=1).sum()),
    }


def _foot_sliding(
    t: np.ndarray, pos: np.ndarray, valid: np.ndarray, names: list[str], cfg: ValidityConfig
) -> dict:
    feet = [
        k for k, n in enumerate(names) if n in (Keypoint.LEFT_FOOT.value, Keypoint.RIGHT_FOOT.value)
    ]
    out: dict = {"phases": 0, "max_drift_m": 0.0, "worst": None, "floor_z_m": None}
    if len(t) < 3 or not feet:
        return out
    z = pos[:, feet, 2][valid[:, feet]]
    if not len(z):
        return out
    floor = float(np.percentile(z, 2))
    out["floor_z_m"] = round(floor, 4)
    dt = np.maximum(np.gradient(t), 1e-6)
    for k in feet:
        xy = pos[:, k, :2]
        speed = np.linalg.norm(np.gradient(xy, axis=0), axis=1) / dt
        support = (
            valid[:, k]
            & (pos[:, k, 2] - floor < cfg.support_height_m)
            & (speed < cfg.support_speed_m_s)
        )
        for a, b in _runs(support):
            if t[b - 1] - t[a] < cfg.min_support_s:
                continue
            out["phases"] += 1
            drift = float(np.linalg.norm(xy[a:b] - xy[a], axis=1).max())
            if drift > out["max_drift_m"]:
                out["max_drift_m"] = round(drift, 4)
                out["worst"] = {
                    "keypoint": names[k],
                    "from_s": round(float(t[a] - t[0]), 3),
                    "to_s": round(float(t[b - 1] - t[0]), 3),
                }
    return out


def check_episode(rec_parts: list, cfg: ValidityConfig = ValidityConfig()) -> EpisodeReport:
    """Check one episode given its :class:`~services.recorder.reader.Recording` parts (in order)."""
    meta = rec_parts[0].episode() if rec_parts else {}
    kp_t, kp_pos, kp_valid, ref_res, ref_conv, ref_q = [], [], [], [], [], []
    undecodable = 0
    log_times = []
    end_ns = 0
    for rec in rec_parts:
        for m in rec.messages:
            log_times.append(m.log_time_ns)
            if m.schema == KeypointFrame.SCHEMA:
                try:
                    msg = decode(m.data, KeypointFrame)
                except MessageError:
                    undecodable += 1
                    continue
                kp_t.append(msg.stamp_ns)
                kp_pos.append(msg.pos_m)
                kp_valid.append(msg.valid)
            elif m.schema == Reference.SCHEMA:
                try:
                    msg = decode(m.data, Reference)
                except MessageError:
                    undecodable += 1
                    continue
                ref_res.append(msg.residual_m)
                ref_conv.append(msg.converged)
                ref_q.append(msg.joint_pos)
        for end in rec.metadata_named("bifrost.episode_end"):
            end_ns = max(end_ns, int(end.get("stopped_ns", 0) or 0))
    start_ns = int(meta.get("started_ns", 0) or 0) or (min(log_times) if log_times else 0)
    end_ns = end_ns or (max(log_times) if log_times else start_ns)
    lay = meta.get("layout", "")
    n_kp = len(kp_pos[0]) if kp_pos else (7 if lay == "K7" else 5)
    names = [k.value for k in layout(n_kp)]
    reasons: list[str] = []
    if kp_pos and len({len(p) for p in kp_pos}) > 1:
        reasons.append("keypoint frames of different layouts in one episode")
        keep = [i for i, p in enumerate(kp_pos) if len(p) == n_kp]
        kp_t, kp_pos, kp_valid = (
            [kp_t[i] for i in keep],
            [kp_pos[i] for i in keep],
            [kp_valid[i] for i in keep],
        )
    order = np.argsort(np.asarray(kp_t, dtype=np.int64), kind="stable")
    t = (np.asarray(kp_t, dtype=np.int64)[order] * 1e-9) if kp_t else np.zeros(0)
    pos = np.asarray(kp_pos, dtype=float)[order] if kp_pos else np.zeros((0, n_kp, 3))
    valid = np.asarray(kp_valid, dtype=bool)[order] if kp_valid else np.zeros((0, n_kp), bool)

    tracking = _tracking(t, valid, cfg)
    if len(valid):
        tracking["invalid_by_keypoint"] = {
            n: int((~valid[:, k]).sum()) for k, n in enumerate(names) if (~valid[:, k]).any()
        }
    tracking["undecodable"] = undecodable
    jumps = _jumps(t, pos, valid, names, cfg)
    res = (
        np.asarray([np.max(r) if len(r) else 0.0 for r in ref_res], dtype=float)[:, None]
        if ref_res
        else np.zeros((0, 1))
    )
    skr = _skr(res, np.asarray(ref_conv, dtype=bool), cfg)
    limits = _limits(np.asarray(ref_q, dtype=float).reshape(-1, len(JOINT_NAMES)), cfg)
    sliding = _foot_sliding(t, pos, valid, names, cfg)
    duration = float(t[-1] - t[0]) if len(t) > 1 else 0.0

    if not len(t):
        reasons.append("no keypoint frames recorded")
    elif duration < cfg.min_duration_s:
        reasons.append(f"too short: {duration:.2f} s of keypoints < {cfg.min_duration_s} s")
    if tracking["longest_gap_s"] > cfg.max_gap_s:
        reasons.append(f"tracking gap of {tracking['longest_gap_s']:.3f} s > {cfg.max_gap_s} s")
    if tracking["invalid_fraction"] > cfg.max_invalid_fraction:
        reasons.append(
            f"invalid keypoints in {100 * tracking['invalid_fraction']:.1f}% of frames "
            f"> {100 * cfg.max_invalid_fraction:.1f}% ({tracking['invalid_by_keypoint']})"
        )
    if jumps["count"] > cfg.max_jumps:
        w = jumps["worst"]
        reasons.append(
            f"{jumps['count']} keypoint jump(s) > {cfg.max_jumps}; worst: {w['keypoint']} moved "
            f"{w['step_m']:.3f} m in one frame at {w['at_s']:.2f} s (bound {w['bound_m']:.3f} m)"
        )
    if not ref_q:
        if cfg.require_reference:
            reasons.append("no SKR references recorded (was the retarget service running?)")
    else:
        if skr["bad_fraction"] > cfg.max_residual_fraction:
            reasons.append(
                f"SKR residual > {cfg.residual_bound_m} m or unconverged in"
                f" {100 * skr['bad_fraction']:.1f}% of frames >"
                f" {100 * cfg.max_residual_fraction:.1f}% (p95 {skr['residual_m_p95']:.3f} m, max"
                f" {skr['residual_m_max']:.3f} m)"
            )
        if limits["beyond_limit_frames"]:
            reasons.append(
                f"reference beyond a joint limit in {limits['beyond_limit_frames']} frame(s) "
                f"({next(iter(limits['worst_joints']))})"
            )
        if limits["at_limit_fraction"] > cfg.max_limit_fraction:
            top = max(limits["at_limit_by_joint"].items(), key=lambda kv: kv[1])
            reasons.append(
                f"a joint within {cfg.limit_margin_rad} rad of its limit in"
                f" {100 * limits['at_limit_fraction']:.1f}% of frames >"
                f" {100 * cfg.max_limit_fraction:.1f}% (mostly {top[0]}: {100 * top[1]:.1f}%)"
            )
    if sliding["max_drift_m"] > cfg.max_slide_m:
        w = sliding["worst"]
        reasons.append(
            f"foot sliding in support: {w['keypoint']} drifted {sliding['max_drift_m']:.3f} m "
            f"between {w['from_s']:.2f} s and {w['to_s']:.2f} s (> {cfg.max_slide_m} m)"
        )
    return EpisodeReport(
        episode=meta.get("episode", rec_parts[0].path.stem if rec_parts else ""),
        task=meta.get("task", ""),
        operator=meta.get("operator", ""),
        layout=lay or f"K{n_kp}",
        files=[str(r.path) for r in rec_parts],
        start_ns=start_ns,
        end_ns=end_ns,
        duration_s=round(duration, 3),
        keypoint_frames=int(len(t)),
        reference_frames=len(ref_q),
        tracking=tracking,
        jumps=jumps,
        skr=skr,
        joint_limits=limits,
        foot_sliding=sliding,
        reasons=reasons,
    )


def _groups(episodes: list[EpisodeReport]) -> list[GroupReport]:
    by: dict[tuple[str, str], list[EpisodeReport]] = defaultdict(list)
    for e in episodes:
        by[(e.operator, e.task)].append(e)
    out = []
    for (operator, task), eps in sorted(by.items()):
        start = min(e.start_ns for e in eps)
        span = max(1e-9, (max(e.end_ns for e in eps) - start) * 1e-9)
        valid = sum(e.valid for e in eps)
        first = sum(e.valid and (e.end_ns - start) * 1e-9 <= TABLE_WINDOW_S for e in eps)
        out.append(
            GroupReport(
                operator=operator,
                task=task,
                episodes=len(eps),
                valid=valid,
                span_s=round(span, 2),
                valid_per_10min=round(valid * TABLE_WINDOW_S / span, 2),
                valid_in_first_10min=first,
            )
        )
    return out


def check_files(
    files: list[str] | tuple[str, ...],
    cfg: ValidityConfig = ValidityConfig(),
    progress: bool = False,
) -> ValidityReport:
    """Read the files, join the parts of each episode, check every episode."""
    parts: dict[str, list] = defaultdict(list)
    for f in tqdm(files, desc="reading", unit="file", disable=not progress):
        rec = read_recording(f)
        meta = rec.episode()
        parts[meta.get("episode", rec.path.stem)].append((int(meta.get("part", 0) or 0), rec))
    episodes = [
        check_episode([r for _, r in sorted(p, key=lambda x: x[0])], cfg) for p in parts.values()
    ]
    episodes.sort(key=lambda e: e.start_ns)
    return ValidityReport(episodes=episodes, groups=_groups(episodes))


def format_report(report: ValidityReport) -> str:
    lines = []
    for e in report.episodes:
        state = "VALID  " if e.valid else "INVALID"
        lines.append(
            f"{state} {e.episode}  task={e.task!r} operator={e.operator!r} {e.layout}"
            f" {e.duration_s:.1f} s, {e.keypoint_frames} keypoint / {e.reference_frames} reference"
            " frames"
        )
        lines.append(
            f"        gaps {e.tracking['gaps']} (longest {e.tracking['longest_gap_s']:.3f} s),"
            f" invalid {100 * e.tracking['invalid_fraction']:.1f}%, jumps {e.jumps['count']}, SKR"
            f" residual p95 {e.skr.get('residual_m_p95', float('nan')):.3f} m, min joint margin"
            f" {e.joint_limits.get('min_margin_rad', float('nan')):.3f} rad, support phases"
            f" {e.foot_sliding['phases']} (max drift {e.foot_sliding['max_drift_m']:.3f} m)"
        )
        for r in e.reasons:
            lines.append(f"        - {r}")
    lines.append("")
    lines.append(
        "operator / task: valid / episodes over the span -> valid per 10 min (Table I); valid in"
        " first 10 min"
    )
    for g in report.groups:
        lines.append(
            f"  {g.operator or '-'} / {g.task}: {g.valid}/{g.episodes} over {g.span_s:.0f} s -> "
            f"{g.valid_per_10min:.1f} per 10 min; {g.valid_in_first_10min} in the first 10 min"
        )
    return "\n".join(lines)


def main(cfg: ValidityConfig) -> int:
    """CLI: print the report; exit status 0 if every episode is valid, 1 otherwise."""
    if not cfg.files:
        print(
            "give one or more recordings: python -m services.recorder.validity FILE...",
            file=sys.stderr,
        )
        return 2
    missing = [f for f in cfg.files if not Path(f).is_file()]
    if missing:
        print(f"no such recording(s): {', '.join(missing)}", file=sys.stderr)
        return 2
    report = check_files(cfg.files, cfg, progress=not cfg.json and len(cfg.files) > 3)
    print(json.dumps(report.as_dict(), indent=1) if cfg.json else format_report(report))
    return 0 if all(e.valid for e in report.episodes) else 1


if __name__ == "__main__":
    raise SystemExit(main(tyro.cli(ValidityConfig)))
