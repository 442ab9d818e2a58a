"""Defaults that the command line shows (``fusion --help``, every sub-parser's help), defined once here, in a
module that imports nothing: their own modules are heavy to import (``fusion.live``'s ``__init__`` brings the
session, the estimators' setup and numpy; ``fusion.thesis_experiments`` numpy), and ``fusion --help`` and
``fusion info`` build every sub-parser. The modules that use them import them from here."""

# fusion live (fusion/live/)
LIVE_ESTIMATORS = ("fixed-lag", "isam2")     # the incremental estimators a stream can run
DEFAULT_HOST = "127.0.0.1"                   # the Foxglove WebSocket server: this machine only unless --host
DEFAULT_PORT = 8765                          # Foxglove's own default port
DEFAULT_BAUD = 9600                          # the thesis firmware's serial line
DEFAULT_PERIOD_S = 0.05                      # the thesis firmware's line period (20 Hz)

# fusion thesis (fusion/thesis_experiments.py)
THESIS_DEFAULT_SEED = 0
THESIS_QUICK_DRIFT_S = 600.0                 # --quick: the one-hour static record shortened to this
