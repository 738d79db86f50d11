"""The version of bipcons (written into every result's meta.json and the CLI's ``--version``)."""

__version__ = "0.2.0"
