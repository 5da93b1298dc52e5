"""ferry_robot: the runtime that ships to the Tiago++ (numpy + opencv + onnxruntime, Python >= 3.8)."""

__version__ = "0.1.0"

# Canonical FER2013 label order (index = class id).
LABELS = ("angry", "disgust", "fear", "happy", "sad", "surprise", "neutral")


def __getattr__(name: str):  # the fer-style API, imported on first use (the ROS node and CLI do not need it)
    if name == "EmotionRecognizer":
        from ferry_robot.api import EmotionRecognizer

        return EmotionRecognizer
    raise AttributeError("module 'ferry_robot' has no attribute {!r}".format(name))
