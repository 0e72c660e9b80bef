"""Trainer for the PWFS CNN reconstructor: data.py (datasets, preprocessing), model.py (the CNN), config.py
(TrainConfig, presets), train.py (training loop, checkpoints), export.py (model format + ONNX); its evaluation
is pwfs_evaluation/."""
