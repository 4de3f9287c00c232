"""The sim's world and camera on the bus: the seeded world built on a thread of its own, the
camera's frames on `camera/frame`, the world's persons on `world/truth` once built and on
request (a zenoh get on its key)."""
from __future__ import annotations

import threading
import time

from services.common import topics as tp
from services.common.service import ServiceContext
from services.sim.bus_messages import camera_frame_msg, world_truth_msg
from services.sim.sim_runtime import CameraWorker, PoseSnapshot, vehicle_index


class WorldAndCamera:
    """Generates the seeded world on a background thread (seconds for the default 300 x 250 m),
    then serves the camera and the world's ground truth."""

    def __init__(self, ctx: ServiceContext):
        self.ctx = ctx
        self.world = None
        self.ready = threading.Event()
        sim = ctx.cfg.sim
        self.frame_pub = ctx.bus.publisher("camera/frame")
        self.worker = CameraWorker(self._publish_frame) if sim.camera_enabled else None
        self._truth_pub = ctx.bus.publisher("world/truth")
        key = tp.TOPICS["world/truth"].key()
        self._queryable = ctx.bus.session.declare_queryable(key, self._on_query)
        # The world is the camera's: without a camera (benches) its seconds of CPU would only
        # compete with the physics loop for the GIL.
        if sim.camera_enabled:
            threading.Thread(target=self._build, daemon=True, name="world").start()

    def _build(self) -> None:
        from services.shared.camera import BodyCamera
        from services.shared.world import generate_world
        ctx = self.ctx
        t0 = time.perf_counter()
        # one world per run: every vehicle's sim builds the same one from run.seed
        wcfg = ctx.cfg.sim.world.model_copy(update={"seed": int(ctx.cfg.run.seed)})
        try:
            self.world = generate_world(wcfg)
        except Exception:
            ctx.log.exception("world generation failed: no camera, no world truth")
            return
        ctx.bus.info["world_s"] = round(time.perf_counter() - t0, 2)
        ctx.bus.info["world_persons"] = len(self.world.persons)
        if self.worker is not None:
            self.worker.camera = BodyCamera(ctx.cfg.sim.camera, self.world,
                                            seed=int(ctx.cfg.run.seed) + 1000 * vehicle_index(ctx.vehicle))
        self.ready.set()
        self._truth_pub.put(world_truth_msg(self.world, ctx.clock.now()), stamp=ctx.clock.now())
        ctx.log.info("world ready (%d persons, %.1f s)", len(self.world.persons),
                     time.perf_counter() - t0)

    def _on_query(self, query) -> None:
        if self.world is None:
            return   # not ready: no reply (the asker retries)
        try:
            msg = world_truth_msg(self.world, self.ctx.clock.now())
            msg.seq = 0
            query.reply(query.key_expr, msg.encode())
        except Exception:
            self.ctx.log.exception("world/truth query failed")

    def _publish_frame(self, frame) -> None:
        self.frame_pub.put(camera_frame_msg(frame), stamp=frame.sim_time)

    def offer(self, snap: PoseSnapshot, missed: int) -> int | None:
        return self.worker.offer(snap, missed) if self.worker is not None else None

    def worker_lossless(self) -> None:
        if self.worker is not None:
            self.worker.lossless = True

    def frames_done(self) -> int:
        """Shots finished (rendered and published, or failed)."""
        return self.worker.done if self.worker is not None else 0

    def stats(self) -> dict:
        return self.worker.stats() if self.worker is not None else {"camera": "off"}

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()
        try:
            self._queryable.undeclare()
        except Exception:
            pass
