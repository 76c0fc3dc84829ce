"""Pure positioning algorithms: numpy, OpenCV and the standard library only.

Conventions (shared by every module in this package):

- World frame: x east, y north, z up, metres. Yaw counter-clockwise from +x, degrees.
- Camera frame: OpenCV (x right, y down, z along the optical axis). Pixel (u, v) with the
  origin at the centre of the top-left pixel.
- A camera pose is ``R_wc`` (3, 3), the rotation taking camera axes to world axes, and
  ``position`` (3,), the camera centre in world metres. A point ``p_w`` is seen at
  ``p_c = R_wc.T @ (p_w - position)``.
- Orientation angles: ``R_wc = Rz(yaw) @ Ry(pitch) @ Rx(roll)``; at yaw = pitch = roll = 0 the
  camera looks straight up with its x axis east (the level, upward-looking reference).
  ``yaw`` is then the heading of the camera's x axis in the world (``heading_deg``).
- ``gravity_cam``: unit vector of gravity (towards the floor) in camera axes, as an
  accelerometer gives it; a level upward-looking camera has ``[0, 0, -1]``.
- Lamp and camera timings are microseconds.
"""
