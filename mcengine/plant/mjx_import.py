"""``mujoco.mjx``, imported once without its start-up chatter.

mujoco-mjx 3.17 prints "Failed to import warp" to *stdout* when the optional
Warp backend is absent (it always is here: we use the JAX implementation), which
would pollute tables that users pipe from ``mcengine``. Swallow only that.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

__all__ = ["mjx"]
