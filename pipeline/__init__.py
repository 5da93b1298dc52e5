"""The roof: the pipeline that composes ferry's stages from a typed recipe (``python -m pipeline.run``)."""
