"""Latency calibration tools, following UMI.

* Camera latency: film a screen that shows the current time as a pattern
  (:func:`timecode_image`: a white-framed 6 x 6 grid, 32 cells the Gray code of the
  display time in ms, 4 corner cells fixing orientation). Each camera frame is decoded
  (:func:`decode_timecode`: Otsu threshold, largest quadrilateral, perspective warp, cell
  sampling) and ``stamp - displayed time`` is collected; the latency is their median minus
  half the display refresh period (the shown time is the refresh start; the exposure falls
  anywhere in the refresh interval). Gray code makes a frame caught between two codes
  decode to one of them (adjacent codes differ in one bit).
* Gripper / robot latency: command a rich signal, measure the response, and find the lag
  that maximises the cross-correlation of the two (:func:`estimate_delay`), on a common
  1 ms grid with parabolic refinement of the peak.

CLI: ``python -m services.policy.calibrate {pattern,signals,robot,camera} ...`` writes or
updates the latency JSON of :class:`~services.policy.latency.LatencyCalibration`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from common.errors import ConfigError
from services.policy.latency import LatencyCalibration

__all__ = [
    "DelayEstimate",
    "decode_timecode",
    "estimate_camera_latency",
    "estimate_delay",
    "timecode_image",
]

GRID = 6
DATA_BITS = 32
_CORNERS = {(0, 0): 1, (0, GRID - 1): 1, (GRID - 1, 0): 1, (GRID - 1, GRID - 1): 0}
_DATA_CELLS = [(r, c) for r in range(GRID) for c in range(GRID) if (r, c) not in _CORNERS]


# ---------------------------------------------------------------------------- signals


@dataclass(frozen=True)
class DelayEstimate:
    """Lag of a measured signal behind its command.

    Attributes:
        delay_s: measured(t) ~ command(t - delay_s) [s].
        peak: Normalized cross-correlation at the peak (1: identical shapes).
    """

    delay_s: float
    peak: float


def estimate_delay(
    t_cmd_s: npt.ArrayLike,
    cmd: npt.ArrayLike,
    t_meas_s: npt.ArrayLike,
    meas: npt.ArrayLike,
    max_lag_s: float = 0.5,
    dt_s: float = 0.001,
    derivative: bool = True,
) -> DelayEstimate:
    """Delay of ``meas`` behind ``cmd`` by cross-correlation (each sampled at its own stamps).

    Args:
        t_cmd_s, cmd: Command stamps [s] and values.
        t_meas_s, meas: Measurement stamps [s] and values.
        max_lag_s: Largest delay searched, both signs [s].
        dt_s: Resampling grid [s].
        derivative: Correlate the time derivatives (edges), which ignores offsets and
            slow drifts between command and measurement.
    """
    t_cmd_s, cmd = np.asarray(t_cmd_s, float), np.asarray(cmd, float)
    t_meas_s, meas = np.asarray(t_meas_s, float), np.asarray(meas, float)
    start, stop = max(t_cmd_s[0], t_meas_s[0]), min(t_cmd_s[-1], t_meas_s[-1])
    if stop - start < 4 * max_lag_s:
        raise ConfigError(
            f"signals overlap for {stop - start:.2f} s; need at least {4 * max_lag_s:.2f} s "
            f"(4 x max_lag_s) for a delay estimate"
        )
    grid = np.arange(start, stop, dt_s)
    a, b = np.interp(grid, t_cmd_s, cmd), np.interp(grid, t_meas_s, meas)
    if derivative:
        a, b = np.gradient(a), np.gradient(b)
    a, b = a - a.mean(), b - b.mean()
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        raise ConfigError("a signal is constant; command something that moves")
    n = len(grid)
    size = 1 << int(np.ceil(np.log2(2 * n)))
    corr = np.fft.irfft(
        np.conj(np.fft.rfft(a, size)) * np.fft.rfft(b, size), size
    )  # corr[k] = sum a[i] b[i+k]
    max_k = int(round(max_lag_s / dt_s))
    lags = np.arange(-max_k, max_k + 1)
    vals = corr[lags % size] / (na * nb)
    i = int(np.argmax(vals))
    shift = 0.0
    if 0 < i < len(vals) - 1:
        y0, y1, y2 = vals[i - 1], vals[i], vals[i + 1]
        den = y0 - 2 * y1 + y2
        shift = 0.5 * (y0 - y2) / den if den != 0 else 0.0
    return DelayEstimate(delay_s=(lags[i] + shift) * dt_s, peak=float(vals[i]))


# ---------------------------------------------------------------------------- camera


def _gray(n: int) -> int:
    return n ^ (n >> 1)


def _ungray(g: int) -> int:
    n = 0
    while g:
        n ^= g
        g >>= 1
    return n


def timecode_image(t_ms: int, size_px: int = 480, margin_px: int = 40) -> np.ndarray:
    """Grey uint8 image showing ``t_ms`` (mod 2**32) as the time-code pattern.

    Layout: black canvas, a white frame (one cell thick) around a black 6 x 6 grid
    area, cells drawn white for 1 bits; corner cells TL, TR, BL white and BR black.
    """
    code = _gray(int(t_ms) % (1 << DATA_BITS))
    bits = [(code >> (DATA_BITS - 1 - i)) & 1 for i in range(DATA_BITS)]
    inner = size_px - 2 * margin_px
    cell = inner // (GRID + 2)
    img = np.zeros((size_px, size_px), np.uint8)
    o = margin_px
    side = cell * (GRID + 2)
    img[o : o + side, o : o + side] = 255
    img[o + cell : o + side - cell, o + cell : o + side - cell] = 0
    values = dict(_CORNERS)
    values.update(zip(_DATA_CELLS, bits, strict=True))
    pad = max(cell // 10, 1)
    for (r, c), v in values.items():
        if v:
            y, x = o + cell * (r + 1), o + cell * (c + 1)
            img[y + pad : y + cell - pad, x + pad : x + cell - pad] = 255
    return img


def _order_corners(pts: np.ndarray) -> np.ndarray:
    s, d = pts.sum(axis=1), np.diff(pts, axis=1).ravel()
    return np.array(
        [pts[np.argmin(s)], pts[np.argmin(d)], pts[np.argmax(s)], pts[np.argmax(d)]], np.float32
    )


def decode_timecode(image: np.ndarray) -> int | None:
    """The time (ms mod 2**32) shown in a camera image of the pattern, or None."""
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    gray = cv2.GaussianBlur(gray, (3, 3), 0)
    _, bw = cv2.threshold(gray, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    contours, _ = cv2.findContours(bw, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    outer = max(contours, key=cv2.contourArea)
    quad = cv2.approxPolyDP(outer, 0.03 * cv2.arcLength(outer, True), True)
    if len(quad) != 4 or cv2.contourArea(quad) < 0.02 * gray.size:
        return None
    n = GRID + 2
    cell = 20
    dst = np.array([[0, 0], [n * cell, 0], [n * cell, n * cell], [0, n * cell]], np.float32)
    h = cv2.getPerspectiveTransform(_order_corners(quad.reshape(4, 2).astype(np.float32)), dst)
    warped = cv2.warpPerspective(gray, h, (n * cell, n * cell)).astype(float)
    centers = (np.arange(GRID) + 1.5) * cell
    q = cell // 4
    levels = np.array(
        [
            [warped[int(y) - q : int(y) + q, int(x) - q : int(x) + q].mean() for x in centers]
            for y in centers
        ]
    )
    for _ in range(4):  # orientation: find the rotation whose corners read W W / W B
        white = np.mean([levels[0, 0], levels[0, -1], levels[-1, 0]])
        black = levels[-1, -1]
        if white - black > 40 and min(levels[0, 0], levels[0, -1], levels[-1, 0]) > black:
            thr = (white + black) / 2
            bits = [int(levels[r, c] > thr) for r, c in _DATA_CELLS]
            code = int("".join(map(str, bits)), 2)
            return _ungray(code)
        levels = np.rot90(levels)
    return None


def unwrap_ms(code_ms: int, near_ms: int) -> int:
    """The full display time [ms] whose low 32 bits are ``code_ms``, closest to ``near_ms``."""
    m = 1 << DATA_BITS
    return near_ms - ((near_ms - code_ms + m // 2) % m - m // 2)


def estimate_camera_latency(
    frames: list[tuple[int, np.ndarray]], display_period_s: float = 1 / 60, min_frames: int = 10
) -> tuple[float, int]:
    """Camera latency [s] from (frame stamp [ns], image) pairs of the filmed pattern.

    Returns:
        (latency_s, frames decoded).
    """
    lat = []
    for stamp_ns, img in frames:
        code = decode_timecode(img)
        if code is None:
            continue
        stamp_ms = stamp_ns // 1_000_000
        shown_ms = unwrap_ms(code, stamp_ms)
        lat.append((stamp_ns - shown_ms * 1_000_000) * 1e-9)
    if len(lat) < min_frames:
        raise ConfigError(
            f"only {len(lat)} of {len(frames)} frames show a readable time code "
            f"(need {min_frames}); fill more of the view with the screen, keep it in focus"
        )
    return float(np.median(lat) - display_period_s / 2), len(lat)


# ---------------------------------------------------------------------------- CLI


@dataclass(frozen=True)
class Pattern:
    """Write pattern frames (or show them live with ``--show``) for camera calibration."""

    out: str = "timecode_frames"
    frames: int = 120
    fps: float = 60.0
    size_px: int = 480
    show: bool = False


@dataclass(frozen=True)
class Signals:
    """Delay between two recorded signals in an .npz (t_cmd_s, cmd, t_meas_s, meas)."""

    npz: str
    field: str = "gripper_s"
    calibration: str = "latency.json"
    max_lag_s: float = 0.5


@dataclass(frozen=True)
class Robot:
    """Robot action latency from an mcap: joint command q_des[j] versus robot state q[j]."""

    mcap: str
    joint: int = 3
    calibration: str = "latency.json"
    max_lag_s: float = 0.5


@dataclass(frozen=True)
class Camera:
    """Camera latency from an mcap of camera frames filming the pattern."""

    mcap: str
    side: str = "left"
    display_period_s: float = 1 / 60
    calibration: str = "latency.json"


def _update(path: str, field: str, value: float) -> dict:
    p = Path(path)
    cal = LatencyCalibration.load(p) if p.exists() else LatencyCalibration()
    if field not in {f.name for f in dataclasses.fields(cal)}:
        raise ConfigError(f"unknown latency {field!r}; valid: {', '.join(cal.to_dict())}")
    cal = dataclasses.replace(cal, **{field: float(value)})
    cal.save(p)
    return cal.to_dict()


def main(argv=None) -> None:
    import time

    import tyro

    from common.messages import CameraFrame, JointCommand, RobotState, decode

    cmd = tyro.cli(Pattern | Signals | Robot | Camera, args=argv)
    if isinstance(cmd, Pattern):
        out = Path(cmd.out)
        out.mkdir(parents=True, exist_ok=True)
        period = 1.0 / cmd.fps
        for i in range(cmd.frames if not cmd.show else 10**9):
            t_ms = time.time_ns() // 1_000_000
            img = timecode_image(t_ms, cmd.size_px)
            if cmd.show:
                cv2.imshow("bifrost timecode", img)
                if cv2.waitKey(max(int(period * 1000), 1)) == 27:
                    break
            else:
                cv2.imwrite(str(out / f"{i:05d}_{t_ms}.png"), img)
        print(json.dumps({"frames": cmd.frames, "out": str(out)}))
        return
    if isinstance(cmd, Signals):
        d = np.load(cmd.npz)
        est = estimate_delay(d["t_cmd_s"], d["cmd"], d["t_meas_s"], d["meas"], cmd.max_lag_s)
        print(
            json.dumps(
                {
                    cmd.field: est.delay_s,
                    "peak": est.peak,
                    "file": _update(cmd.calibration, cmd.field, est.delay_s),
                }
            )
        )
        return
    from mcap.reader import make_reader

    with open(cmd.mcap, "rb") as fh:
        msgs = [(ch.topic, m.data) for _s, ch, m in make_reader(fh).iter_messages()]
    if isinstance(cmd, Robot):
        cmds = [decode(d) for k, d in msgs if k.endswith("controller/command")]
        states = [decode(d) for k, d in msgs if k.endswith("robot/state")]
        cmds = [c for c in cmds if isinstance(c, JointCommand)]
        states = [s for s in states if isinstance(s, RobotState)]
        est = estimate_delay(
            [c.stamp_ns * 1e-9 for c in cmds],
            [c.q_des[cmd.joint] for c in cmds],
            [s.stamp_ns * 1e-9 for s in states],
            [s.q[cmd.joint] for s in states],
            cmd.max_lag_s,
        )
        print(
            json.dumps(
                {
                    "robot_action_s": est.delay_s,
                    "peak": est.peak,
                    "file": _update(cmd.calibration, "robot_action_s", est.delay_s),
                }
            )
        )
        return
    frames = []
    for k, d in msgs:
        if k.endswith(f"camera/{cmd.side}"):
            f = decode(d)
            if isinstance(f, CameraFrame):
                frames.append(
                    (
                        f.stamp_ns,
                        cv2.imdecode(np.frombuffer(f.data, np.uint8), cv2.IMREAD_GRAYSCALE),
                    )
                )
    lat, n = estimate_camera_latency(frames, cmd.display_period_s)
    print(
        json.dumps(
            {
                "camera_s": lat,
                "frames_decoded": n,
                "file": _update(cmd.calibration, "camera_s", lat),
            }
        )
    )


if __name__ == "__main__":
    main()
