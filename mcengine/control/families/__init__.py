"""The built-in controller families, one module each (see :mod:`mcengine.control.family`)."""
