"""What the pipeline does: pure, Prefect-free stage functions and the vocabulary they share."""
