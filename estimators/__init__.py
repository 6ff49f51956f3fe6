"""gripforce.estimators: grip force from video (spatial, temporal and Kalman-fused streams)."""
