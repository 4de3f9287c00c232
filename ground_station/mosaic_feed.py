"""The station's feed of camera frames into the mosaic (ground_station.mosaic): a vehicle's frame
goes to the mosaic of the mission it flies; the mosaic the page draws.

MosaicFeed is a part of ground_station.station.GroundStation (it uses the station's `gs`
config, `store`, `mosaic`, `home` and `_vehicle`).
"""
from __future__ import annotations

import logging

from ground_station.store import StoreUnavailable
from services.common import messages as m

log = logging.getLogger("sar.ground_station")


class MosaicFeed:
    """Frames in, the mosaic's description out."""

    def _on_frame(self, key: str, msg: m.CameraFrameMsg) -> None:
        live = self._vehicle(key)
        if live is None:
            return
        mission_id = live.mission.mission_id if live.mission is not None else ""
        self.mosaic.offer(live.vehicle, mission_id or "no-mission", msg)

    def _make_mosaic(self, mission_id: str, frame: m.CameraFrameMsg):
        from ground_station.mosaic import Mosaic, zoom_for_gsd
        home = self.home()
        fx = float(frame.K[0]) if frame.K else 0.0
        if home is None or not fx > 0:
            return None
        mc = self.gs.mosaic
        zoom = mc.max_zoom or zoom_for_gsd(home.lat, max(float(frame.cam_pos[2]), 1.0) / fx)
        if mc.keep_missions:
            gone = self.store.prune_mosaics(mc.keep_missions, mission_id)
            if gone:
                log.info("mosaic: the tiles of %d older mission(s) deleted "
                         "(ground_station.mosaic.keep_missions=%d)", gone, mc.keep_missions)
        return Mosaic(self.store, mission_id, home, zoom, mc.levels, mc.cache_tiles)

    def mosaic_info(self) -> dict | None:
        """The mosaic the page draws: the one being built (from memory: this runs on the
        stream's event loop every second), else the newest stored one (read once)."""
        live = self.mosaic.newest() if self.mosaic else None
        if live is not None:
            return live.info()
        if self._stored_mosaic is None:
            try:
                found = self.store.mosaic_missions()
            except StoreUnavailable:
                return None
            self._stored_mosaic = {**found[0], "version": 0} if found else {}
        return self._stored_mosaic or None
