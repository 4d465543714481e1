"""What the renderer's passes share: the packing constants, the renderer's state and its work buffers."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from companion.sim.world import World
from companion.vision.camera import CameraModel

if TYPE_CHECKING:
    from companion.sim.render.sensor import SensorEffects
    from companion.sim.scene import FieldFrame, FieldScene

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

COLS = 1024  #: width of the packed per-pixel arrays
TILE = 16  #: lens pixels are packed tile by tile (tiles of TILE × TILE pixels)
CHUNK_ROWS = 20  #: at most this many packed rows per pipeline chunk (~20 k pixels, its temporaries stay in the L2 cache; of 12-48 measured, 20-29 are fastest)
EB_OFFSET = 100  #: offset of the footprint's exponent byte (positive footprints: e + 100 >= 157)
EB_SKY_MAX = 256 - EB_OFFSET  #: ... and negative ones (rays that miss the ground) at most this
BANK_PAD = 1 << 16  #: range of the random offset into the noise bank


class RenderState:
    """The state every pass of the renderer reads (set by `Renderer.__init__`) and the work buffers."""

    camera: CameraModel
    world: World
    scene: FieldScene | None
    last_frame: FieldFrame | None
    effects: SensorEffects
    seed: int
    lod_bias: float
    mask: NDArray[np.bool_]
    _frame: int
    _pre: dict[str, Any]
    _rows: int
    _chunk_rows: int
    _buf: dict[str, Any]
    _bank: tuple[U8, U8]
    _vig: U8 | None
    _vig_strength: float

    def _buffers(self) -> dict[str, Any]:
        """This renderer's work buffers and, per chunk, the views the pipeline works on."""
        if not hasattr(self, "_buf"):
            step = self._chunk_rows
            c = (step, COLS)
            buf: dict[str, Any] = {k: np.empty(c, np.float32) for k in ("wz", "qx", "qy", "fl")}
            buf.update({k: np.empty(c, np.uint8) for k in ("eb", "site", "det")})
            buf["ls"] = np.empty(c, np.int32)
            buf["sig"] = np.empty(c, np.uint8)
            buf["part"] = np.empty(c, np.uint8)
            buf["skym"] = np.empty(c, np.uint8)
            buf.update({k: np.empty(c, np.float32) for k in ("irr", "skyv", "dxb", "dyb")})
            buf["l4"] = np.empty((*c, 4), np.float32)
            buf["out"] = np.empty((self._rows, COLS), np.uint8)
            pre = self._pre
            chunks = []  # per chunk: views of the per-camera planes, the output and the work buffers
            for r0 in range(0, self._rows, step):
                r1 = min(r0 + step, self._rows)
                m = r1 - r0
                v = {k: buf[k][:m] for k in ("wz", "fl", "eb", "ls", "qx", "qy", "site", "det")}
                chunks.append((pre["px"][r0:r1], pre["py"][r0:r1], pre["beta"][r0:r1], buf["out"][r0:r1],
                               v["wz"], v["wz"].view(np.int32), v["fl"], v["fl"].view(np.int32), v["eb"], v["ls"],
                               v["qx"], v["qx"].view(np.int32), v["qy"], v["qy"].view(np.int32), v["site"], v["det"]))
            # ... and the field's: light, sky mask and value, downwash displacement, the 4-channel lookup
            buf["chunks"] = [(*ch, *(buf[k][:ch[0].shape[0]] for k in ("irr", "skym", "skyv", "dxb", "dyb", "l4")))
                             for ch in chunks]
            self._buf = buf
        return self._buf
