"""The virtual rig: FSR model, a Python firmware on a pseudo-terminal, the camera scene, sessions."""
