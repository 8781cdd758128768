"""The ``profusion`` command line."""
