"""torchrl_flowvla: flow-matching action policies for TorchRL.

Paper coordinate throughout: flow time ``t = 0`` is noise and ``t = 1`` is data.

``MUJOCO_GL`` defaults to ``egl`` (headless rendering on CPU through Mesa). MuJoCo reads
it when it is first imported, and importing torchrl imports MuJoCo, so import this
package before torchrl (or export ``MUJOCO_GL=egl`` yourself).
"""

import os
import sys

if "MUJOCO_GL" not in os.environ and "mujoco" in sys.modules:
    import warnings

    warnings.warn(
        "mujoco was imported before MUJOCO_GL was set, so offscreen rendering may fail "
        "on a headless machine: export MUJOCO_GL=egl or import torchrl_flowvla before torchrl",
        stacklevel=2,
    )
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
