"""ferry_robot: the runtime that ships to the Tiago++ (numpy + opencv + onnxruntime, Python >= 3.8)."""

__version__ = "0.1.0"

# Canonical FER2013 label order (index = class id).
LABELS = ("angry", "disgust", "fear", "happy", "sad", "surprise", "neutral")
