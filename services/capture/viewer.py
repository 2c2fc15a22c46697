"""Operator view: the human keypoints and the retargeted G1, live in a browser.

``python -m services.capture.viewer [--port 8090] [--bus.robot-id g1]`` then open
``http://127.0.0.1:8090``: the paper's online retargeting preview. The page draws, in a
3-D view you orbit with the mouse (drag: rotate, wheel: zoom), the newest keypoint frame
(orange, with the body's edges; a lost keypoint is drawn hollow) and the G1 posed by the
newest reference (grey links from forward kinematics, blue robot keypoints), with the
SKR residual and the age of each stream; a stream older than ``max_age_s`` is marked
stale rather than shown as if live.

Plain FastAPI + a websocket + a canvas (no JavaScript dependencies, nothing fetched at
run time): ``GET /`` the page, ``GET /scene`` the static description (keypoint names,
link names, skeleton edges), ``GET /state`` one snapshot, ``WS /ws`` the scene then
snapshots at ``rate_hz``. viser (PyPI) would have been the richer choice, but its
current release pins an older ``websockets`` than this environment's.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import tyro
import uvicorn
from fastapi import FastAPI, WebSocket, WebSocketDisconnect
from fastapi.responses import HTMLResponse

from common.bus import Bus, BusConfig
from common.errors import ConfigError, StaleError
from common.g1 import K7, layout
from common.realtime import Ticker
from common.topics import KEYPOINTS, REFERENCE

__all__ = ["OperatorView", "ViewerConfig", "create_app", "run"]

SERVICE = "viewer"


@dataclass(frozen=True)
class ViewerConfig:
    """Operator view settings.

    Attributes:
        bus: How to reach the bus.
        host: Address the HTTP server binds.
        port: Its port.
        rate_hz: Snapshots per second pushed to each browser [Hz].
        max_age_s: A stream older than this is shown as stale [s].
        robot: Draw the retargeted G1 (loads the robot model).
    """

    bus: BusConfig = field(default_factory=BusConfig)
    host: str = "127.0.0.1"
    port: int = 8090
    rate_hz: float = 30.0
    max_age_s: float = 0.5
    robot: bool = True

    def __post_init__(self) -> None:
        if not 0 < self.rate_hz <= 120:
            raise ConfigError(f"rate_hz must be in (0, 120], got {self.rate_hz}")
        if self.max_age_s <= 0:
            raise ConfigError(f"max_age_s must be positive, got {self.max_age_s}")


def human_edges(names: list[str]) -> list[tuple[int, int]]:
    """Skeleton edges between keypoints of a layout (by index)."""
    idx = {n: i for i, n in enumerate(names)}
    pairs = [("pelvis", "left_tcp"), ("pelvis", "right_tcp")]
    for side in ("left", "right"):
        if f"{side}_knee" in idx:
            pairs += [("pelvis", f"{side}_knee"), (f"{side}_knee", f"{side}_foot")]
        else:
            pairs.append(("pelvis", f"{side}_foot"))
    return [(idx[a], idx[b]) for a, b in pairs if a in idx and b in idx]


class _Robot:
    """G1 link positions from a 36-D reference (forward kinematics of every body)."""

    def __init__(self) -> None:
        from common.kinematics import G1Kinematics

        self.kin = G1Kinematics()
        model = self.kin.model
        bodies = [(i, f) for i, f in enumerate(model.frames) if str(f.type) == "BODY"]
        self.links = [f.name for _, f in bodies]
        self.ids = [i for i, _ in bodies]
        body_of_joint = {}
        for k, (_, f) in enumerate(bodies):
            body_of_joint.setdefault(f.parentJoint, k)
        self.edges = []
        for k, (_, f) in enumerate(bodies):
            parent = body_of_joint.get(model.parents[f.parentJoint])
            if parent is not None and parent != k:
                self.edges.append((parent, k))

    def pose(self, q36: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(links (L, 3), robot keypoints (7, 3)) world positions [m]."""
        kp = self.kin.keypoint_poses(q36, K7)  # runs the FK of every frame
        links = np.array([self.kin.data.oMf[i].translation for i in self.ids])
        return links, kp[:, :3, 3]


class OperatorView:
    """The bus side of the view: newest keypoints and reference, and their robot pose."""

    def __init__(self, cfg: ViewerConfig):
        self.cfg = cfg
        self.robot = _Robot() if cfg.robot else None
        self.bus = Bus(cfg.bus, SERVICE)
        try:
            self.keypoints = self.bus.subscriber(KEYPOINTS, newest_only=True)
            self.reference = self.bus.subscriber(REFERENCE)
        except Exception:
            self.bus.close()
            raise
        self.clients = 0
        self.snapshots = 0
        self._lock = threading.Lock()
        self._fk_cache: tuple[int, int, list, list] | None = None

    def scene(self, num_keypoints: int = 5) -> dict:
        names = [k.value for k in layout(num_keypoints)]
        return {
            "type": "scene",
            "robot_id": self.cfg.bus.robot_id,
            "keypoints": names,
            "human_edges": human_edges(names),
            "links": self.robot.links if self.robot else [],
            "link_edges": self.robot.edges if self.robot else [],
            "robot_keypoints": [k.value for k in K7],
        }

    def snapshot(self) -> dict:
        """The newest state, each stream with its age and a stale flag."""
        out: dict = {"type": "state", "t_ns": time.time_ns(), "human": None, "robot": None}
        try:
            kp = self.keypoints.latest(self.cfg.max_age_s)
            out["human"] = {
                "pos_m": np.round(kp.pos_m, 4).tolist(),
                "valid": kp.valid.tolist(),
                "keypoints": [k.value for k in layout(len(kp.pos_m))],
                "seq": kp.seq,
                "age_s": round(self.keypoints.age_s(), 4),
            }
        except StaleError:
            pass
        try:
            ref = self.reference.latest(self.cfg.max_age_s)
            robot = {
                "root_pos_m": ref.root_pos_m.tolist(),
                "residual_m": np.round(ref.residual_m, 4).tolist(),
                "converged": bool(ref.converged),
                "seq": ref.seq,
                "age_s": round(self.reference.age_s(), 4),
            }
            if self.robot is not None:
                key = (ref.seq, ref.stamp_ns)
                with self._lock:  # several browsers share one FK per reference
                    if self._fk_cache is None or self._fk_cache[:2] != key:
                        links, kps = self.robot.pose(ref.as_vector())
                        self._fk_cache = (
                            *key,
                            np.round(links, 4).tolist(),
                            np.round(kps, 4).tolist(),
                        )
                    robot["links_m"], robot["keypoints_m"] = self._fk_cache[2], self._fk_cache[3]
            out["robot"] = robot
        except StaleError:
            pass
        out["stale"] = {"keypoints": out["human"] is None, "reference": out["robot"] is None}
        self.snapshots += 1
        return out

    def heartbeat(self) -> None:
        stale = [
            name
            for name, sub in (("keypoints", self.keypoints), ("reference", self.reference))
            if sub.age_s() > self.cfg.max_age_s
        ]
        self.bus.heartbeat(
            "running" if not stale else "waiting",
            rates_hz={
                "keypoints": self.keypoints.rate.rate_hz(),
                "reference": self.reference.rate.rate_hz(),
            },
            info={"clients": self.clients, "stale": stale, "snapshots": self.snapshots},
        )

    def close(self) -> None:
        self.bus.close()


def create_app(view: OperatorView) -> FastAPI:
    """The page, the scene, snapshots and the websocket stream of one :class:`OperatorView`."""
    period = 1.0 / view.cfg.rate_hz

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        async def beat() -> None:
            while True:
                view.heartbeat()
                await asyncio.sleep(0.5)

        task = asyncio.create_task(beat())
        try:
            yield
        finally:
            task.cancel()

    app = FastAPI(title="bifrost operator view", lifespan=lifespan)

    @app.get("/", response_class=HTMLResponse)
    def page() -> str:
        return PAGE

    @app.get("/scene")
    def scene() -> dict:
        return view.scene()

    @app.get("/state")
    def state() -> dict:
        return view.snapshot()

    @app.websocket("/ws")
    async def stream(ws: WebSocket) -> None:
        await ws.accept()
        view.clients += 1
        try:
            layout_k = 5
            await ws.send_json(view.scene(layout_k))
            ticker = Ticker(period, spin_s=0.0)
            while True:
                snap = await asyncio.to_thread(view.snapshot)
                human = snap["human"]
                if human is not None and len(human["keypoints"]) != layout_k:  # K5 <-> K7 switch
                    layout_k = len(human["keypoints"])
                    await ws.send_json(view.scene(layout_k))
                await ws.send_json(snap)
                await asyncio.sleep(ticker.advance())
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            view.clients -= 1

    return app


def run(cfg: ViewerConfig) -> None:
    view = OperatorView(cfg)
    try:
        print(
            f"bifrost operator view on http://{cfg.host}:{cfg.port} (robot {cfg.bus.robot_id})",
            flush=True,
        )
        uvicorn.Server(
            uvicorn.Config(
                create_app(view),
                host=cfg.host,
                port=cfg.port,
                log_level="warning",
                access_log=False,
            )
        ).run()
    finally:
        view.close()


PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>bifrost operator view</title>
<style>body{margin:0;background:#111;color:#ddd;font:13px monospace}canvas{display:block}
#hud{position:absolute;left:8px;top:6px;white-space:pre}.stale{color:#f55}</style></head>
<body><div id="hud">connecting…</div><canvas id="c"></canvas>
<script>
"use strict";
const cv = document.getElementById("c"), g = cv.getContext("2d"), hud = document.getElementById("hud");
let scene = null, state = null, yaw = -0.6, pitch = 0.35, zoom = 1.0, drag = null;
function resize() { cv.width = innerWidth; cv.height = innerHeight; }
addEventListener("resize", resize); resize();
cv.onmousedown = e => drag = [e.clientX, e.clientY];
onmouseup = () => drag = null;
onmousemove = e => { if (!drag) return; yaw += (e.clientX - drag[0]) * 0.01;
  pitch = Math.max(-1.5, Math.min(1.5, pitch + (e.clientY - drag[1]) * 0.01)); drag = [e.clientX, e.clientY]; };
cv.onwheel = e => { zoom *= e.deltaY > 0 ? 0.9 : 1.1; e.preventDefault(); };
function centre() {  // follow the operator: orbit around the pelvis (or the robot root)
  if (state && state.human) return state.human.pos_m[0];
  if (state && state.robot) return state.robot.root_pos_m;
  return [0, 0, 0.8];
}
function project(p, c) {  // orbit camera, orthographic, z up
  const x = p[0] - c[0], y = p[1] - c[1], z = p[2] - c[2];
  const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
  const u = -sy * x + cy * y, d = cy * x + sy * y, v = z * cp - d * sp;
  const s = Math.min(cv.width, cv.height) * 0.4 * zoom;
  return [cv.width / 2 - u * s, cv.height / 2 - v * s];
}
function line(a, b, c) { const p = project(a, c), q = project(b, c);
  g.beginPath(); g.moveTo(p[0], p[1]); g.lineTo(q[0], q[1]); g.stroke(); }
function dot(p, c, r, fill) { const q = project(p, c); g.beginPath(); g.arc(q[0], q[1], r, 0, 7);
  fill ? g.fill() : g.stroke(); }
function draw() {
  requestAnimationFrame(draw);
  g.clearRect(0, 0, cv.width, cv.height);
  const c = centre();
  g.strokeStyle = "#333"; g.lineWidth = 1;
  const gx = Math.round(c[0]), gy = Math.round(c[1]);
  for (let i = -2; i <= 2; i++) { line([gx + i, gy - 2, 0], [gx + i, gy + 2, 0], c); line([gx - 2, gy + i, 0], [gx + 2, gy + i, 0], c); }
  if (!scene || !state) return;
  const r = state.robot, h = state.human;
  if (r && r.links_m) {
    g.strokeStyle = "#999"; g.lineWidth = 3;
    for (const [a, b] of scene.link_edges) line(r.links_m[a], r.links_m[b], c);
    g.fillStyle = "#4af"; for (const p of r.keypoints_m) dot(p, c, 4, true);
  }
  if (h) {
    g.strokeStyle = "#f93"; g.lineWidth = 2;
    for (const [a, b] of scene.human_edges) if (h.valid[a] && h.valid[b]) line(h.pos_m[a], h.pos_m[b], c);
    g.fillStyle = "#f93"; h.pos_m.forEach((p, i) => dot(p, c, 6, h.valid[i]));
  }
}
function text() {
  if (!state) return;
  const r = state.robot, h = state.human, lines = ["robot " + (scene ? scene.robot_id : "")];
  lines.push(h ? `keypoints  age ${(h.age_s * 1e3).toFixed(0)} ms  lost: ${h.keypoints.filter((_, i) => !h.valid[i]).join(", ") || "none"}`
               : "keypoints  STALE");
  lines.push(r ? `reference  age ${(r.age_s * 1e3).toFixed(0)} ms  SKR residual max ${(Math.max(...r.residual_m) * 100).toFixed(1)} cm${r.converged ? "" : "  NOT CONVERGED"}`
               : "reference  STALE");
  hud.textContent = lines.join("\\n"); hud.className = (!h || !r) ? "stale" : "";
}
function connect() {
  const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws");
  ws.onmessage = e => { const m = JSON.parse(e.data); if (m.type === "scene") scene = m; else { state = m; text(); } };
  ws.onclose = () => { hud.textContent = "disconnected; retrying"; hud.className = "stale"; setTimeout(connect, 1000); };
}
connect(); draw();
</script></body></html>
"""


if __name__ == "__main__":
    run(tyro.cli(ViewerConfig))
