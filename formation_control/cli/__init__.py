"""Command-line tools: one module per console script (argument parsing, exit codes)."""
