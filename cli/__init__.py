"""The ``ficc`` command-line front end (installed as ``ficc_zoo.cli``)."""
