"""A field laptop's cached map tiles as a basemap: an MBTiles file (SQLite, TMS rows) or an XYZ
folder (`{z}/{x}/{y}.png|jpg|jpeg|webp`), given in `ground_station.basemap`. Read-only; the page
draws them under the live mosaic (ground_station/mosaic.py)."""
from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

MEDIA = {"png": "image/png", "jpg": "image/jpeg", "jpeg": "image/jpeg", "webp": "image/webp"}


class TileSource:
    """tile(z, x, y) -> (bytes, media type) or None; `info` says what the page needs."""

    def __init__(self, path: str):
        p = Path(path)
        self.path = p
        self._lock = threading.Lock()
        self._db = None
        if p.is_file():
            try:
                self._db = sqlite3.connect(f"file:{p}?mode=ro", uri=True, check_same_thread=False)
                meta = dict(self._db.execute("SELECT name, value FROM metadata").fetchall())
                zooms = self._db.execute("SELECT MIN(zoom_level), MAX(zoom_level) FROM tiles"
                                         ).fetchone()
            except sqlite3.Error as exc:
                raise ValueError(f"ground_station.basemap {p}: not an MBTiles file ({exc})") \
                    from None
            fmt = meta.get("format", "png").lower()
            if fmt not in MEDIA or zooms[0] is None:
                raise ValueError(f"ground_station.basemap {p}: format {fmt!r} or no tiles")
            self.media = MEDIA[fmt]
            self.info = {"kind": "mbtiles", "format": fmt, "min_zoom": int(zooms[0]),
                         "max_zoom": int(zooms[1]), "name": meta.get("name", p.stem)}
        elif p.is_dir():
            zs = sorted(int(d.name) for d in p.iterdir() if d.is_dir() and d.name.isdigit())
            if not zs:
                raise ValueError(f"ground_station.basemap {p}: no {{z}}/{{x}}/{{y}} tiles")
            self.info = {"kind": "xyz", "min_zoom": zs[0], "max_zoom": zs[-1], "name": p.name}
        else:
            raise ValueError(f"ground_station.basemap {p} not found (an .mbtiles file or an "
                             f"XYZ tile folder)")

    def tile(self, z: int, x: int, y: int) -> tuple[bytes, str] | None:
        if not (0 <= z <= 30 and 0 <= x < 2 ** z and 0 <= y < 2 ** z):
            return None
        if self._db is not None:
            with self._lock:   # MBTiles rows count from the south (TMS)
                row = self._db.execute(
                    "SELECT tile_data FROM tiles WHERE zoom_level=? AND tile_column=? AND "
                    "tile_row=?", (z, x, (1 << z) - 1 - y)).fetchone()
            return (bytes(row[0]), self.media) if row else None
        for ext, media in MEDIA.items():
            f = self.path / str(z) / str(x) / f"{y}.{ext}"
            if f.is_file():
                return f.read_bytes(), media
        return None

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
