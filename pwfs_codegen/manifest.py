"""The code generator's names for the format readers it uses (pwfs_formats): the checked model and
calibration, their hashes, and InputError, the one-line error every bad input raises."""
from pwfs_formats import (CALIB_FILES, calib_hash, load_calibration, load_model, model_hash,  # noqa: F401
                          referenced_npy)
from pwfs_formats import FormatError as InputError  # noqa: F401
from pwfs_formats.model import SUPPORTED_LAYERS  # noqa: F401
