"""The blocks world and the Intuitive Physics Engine: plain science on numpy arrays (no Ray, no MLflow)."""
