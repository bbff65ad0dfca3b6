"""ballplate: the application layer (command line, launcher, bus transport, reports, benchmarks)."""
__version__ = "0.1.0"
