"""Runs of many runs: the paper's tables, the suite, its report, the pipeline, the demo, the cache, export."""
