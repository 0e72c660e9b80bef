"""The on-disk formats of the toolchain: the exported model (docs/model-format.md), the calibration
(docs/calibration-format.md) and the dataset (docs/dataset-format.md) directories, their hashes, and
the quadrant layout of the network input. NumPy and the standard library only, so the code
generator stays installable without torch."""
from .calibration import (CALIB_FILES, Calibration, LinearCalibration, calib_hash, calibration_array,
                          load_calibration, open_calibration)
from .dataset import DATASET_ONLY_PARAMS, CalibrationMismatch, Dataset, check_calibration, open_dataset
from .errors import FormatError, MissingFile
from .hashes import sha256_file
from .linear_base import LinearBase
from .metadata import params, read_metadata
from .model import (FORMAT, VERSION, FluxChannel, Layer, Model, load_exported, load_model, model_hash,
                    read_manifest, referenced_npy, write_model)

__all__ = ["CALIB_FILES", "Calibration", "LinearCalibration", "calib_hash", "calibration_array",
           "load_calibration", "open_calibration", "DATASET_ONLY_PARAMS", "CalibrationMismatch", "Dataset",
           "check_calibration", "open_dataset", "FormatError", "MissingFile", "sha256_file", "LinearBase",
           "params", "read_metadata", "FORMAT", "VERSION", "FluxChannel", "Layer", "Model", "load_exported",
           "load_model", "model_hash", "read_manifest", "referenced_npy", "write_model"]
