"""Ray units of work around ipe/ and cnn/, with the Parquet I/O. Only the driver talks to MLflow."""
