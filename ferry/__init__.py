"""ferry: compress facial-expression-recognition models and ship them to a Tiago++ robot."""

__version__ = "0.1.0"
