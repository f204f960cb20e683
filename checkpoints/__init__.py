"""Bundled models: ``registry.json`` plus one checkpoint folder per bundled model (installed as
``ficc_zoo.checkpoints``). Read it through :mod:`ficc_zoo.registry`, never by hand."""
