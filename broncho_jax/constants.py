"""Facts every layer shares about the camera and the model's frames (docs/architecture.md, "Shared facts").

The one place the frame size is written: renderers, datasets, models, the runtime's camera drivers and
the bundle manifest all read it from here.
"""
from __future__ import annotations

# The bronchoscope's sensor and pinhole intrinsics (pixels at the 392x392 sensor).
SENSOR_WIDTH = 392
SENSOR_HEIGHT = 392
FX, FY, CX, CY = 290.0, 281.4, 203.3, 210.8

# Model input: 85 (W) x 64 (H) x 3, the 4:3 centre crop of the sensor scaled down (ViNT's image size).
FRAME_WIDTH, FRAME_HEIGHT = 85, 64
FRAME_HW = (FRAME_HEIGHT, FRAME_WIDTH)
FRAME_SHAPE = (FRAME_HEIGHT, FRAME_WIDTH, 3)
# (Step sizes and the bending range live beside the action enum, in actions.py.)


# The "separate phantom" of the offline benchmark and of the closed-loop phantom experiments: never train on it.
HELDOUT_PHANTOM_SEED = 1000
