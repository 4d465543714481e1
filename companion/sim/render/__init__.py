"""Renderer: the 8-bit monochrome image the downward camera sees, for a pose in a `World`.

Per camera, once (cached per calibration): every lens pixel's unit ray and angular size. The pixels
are packed tile by tile (16×16 tiles that touch the lens circle; the rest of the square is skipped),
so that neighbouring packed pixels look at neighbouring ground (cache-friendly texture reads) and each
tile has a small cone holding its rays. Rays are kept in the chart p = (x/z, y/z) of the camera frame:
any linear form of a ray divided by z is then affine in p (one `cv2.addWeighted`), and ratios of two
forms, which is all a plane intersection needs, do not depend on that per-pixel scale.

Per frame, chunk by chunk (20 packed rows, whose temporaries stay in the CPU cache), with OpenCV
array operations in float32: every ray is intersected with the ground plane, each layer's texture
coordinate is wrapped into the layer's period, the pyramid level comes from the float exponent of
the pixel's ground footprint (no logarithm; its scale 2^-L is applied exactly by subtracting L from
the exponent bits of the coordinate), and one `cv2.remap` per layer samples its mip atlas bilinearly
(rays that miss the ground are sent by their level to a block of sky in the same atlas).
Boxes are ray-cast face by face, and patches slab by slab, only in the tiles whose ray cone can meet
them. Sensor effects (vignetting, exposure and gain, Gaussian plus shot noise, motion blur from body
rates) are seeded: the same seed and the same sequence of calls give the same images.

Pose: `position_ned` is the camera centre in NED (height h above flat ground is down = −h); roll,
pitch, yaw are the body's ZYX Euler angles in radians; the camera is mounted per R_BODY_CAM.
Pixel convention as in companion/vision/camera.py (integers are pixel centres).
"""

from companion.sim.render.lens import pixel_rays
from companion.sim.render.objects import atlas_gain
from companion.sim.render.renderer import Renderer
from companion.sim.render.sensor import SensorEffects

__all__ = ["Renderer", "SensorEffects", "atlas_gain", "pixel_rays"]
