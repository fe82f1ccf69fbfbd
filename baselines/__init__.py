"""Classical baselines: LQR (python-control) and Kalman filter / RTS smoother (filterpy)."""
