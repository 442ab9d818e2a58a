"""The package version, in a module of its own so that ``logs/`` can name it in the files it writes
without importing the ``fusion`` package (whose ``__init__`` reaches ``fusion.api`` and so ``logs``)."""
__version__ = "0.1.0"
