"""What every layer runs on: MLflow tracking, run tags, precision, threads, child processes, launchers."""
