"""gripforce.rig: everything that touches a serial port or a camera, and the virtual rig."""

__version__ = "0.1.0"
