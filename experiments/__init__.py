"""The `auv` command line: replay, sweeps, result files and figures."""
