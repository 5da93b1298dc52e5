"""ferry: compress facial-expression-recognition models and ship them to a Tiago++ robot."""

# The version lives in one place, ferry_robot.__version__ (pyproject.toml reads it for both distributions).
