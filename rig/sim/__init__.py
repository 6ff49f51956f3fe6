"""The virtual rig: FSR model, a Python firmware on a pty, the camera scene, whole sessions."""
