"""metadata.json of the simulator's directories (docs/calibration-format.md, docs/dataset-format.md)."""
import json
import os

from .errors import FormatError, MissingFile


def read_metadata(d, what):
    """-> the parsed metadata.json of directory d; `what` ("calibration", "dataset") names the
    directory kind in the message when it is absent."""
    path = os.path.join(os.fspath(d), "metadata.json")
    if not os.path.isfile(path):
        raise MissingFile(f"{os.fspath(d)}: not a {what} directory (no metadata.json)")
    try:
        with open(path) as f:
            meta = json.load(f)
    except json.JSONDecodeError as e:
        raise FormatError(f"{path}: not valid JSON: {e}") from None
    if not isinstance(meta, dict):
        raise FormatError(f"{path}: must hold a JSON object")
    return meta


def params(meta):
    """The simulator parameters a metadata.json records: its "params" object, as both documents
    specify ({} when it has none)."""
    p = meta.get("params") if isinstance(meta, dict) else None
    return p if isinstance(p, dict) else {}
