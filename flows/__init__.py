"""How the pipeline is run: Prefect flows and tasks, cache keys, and the CLI."""
