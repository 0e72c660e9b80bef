"""The two input layouts of the network (docs/model-format.md, input.layout) and the pupil mask in
each. "full": the frame as one plane. "quadrants": four planes, channel 2*qr + qc holding
frame[qr*H/2:(qr+1)*H/2, qc*W/2:(qc+1)*W/2], so each pupil image sits in its own plane and one
H/2 x W/2 mask serves all four."""
import numpy as np

LAYOUTS = ("full", "quadrants")


def split(x):
    """(N, H, W) -> (N, 4, H/2, W/2), the quadrants as planes. A NumPy array or a torch tensor (the
    trainer's fresh-noise path re-lays on the GPU): the same index map either way."""
    n, h, w = x.shape
    q = x.reshape(n, 2, h // 2, 2, w // 2)                       # (N, qr, r, qc, c)
    q = q.permute(0, 1, 3, 2, 4) if hasattr(q, "permute") else q.transpose(0, 1, 3, 2, 4)
    return q.reshape(n, 4, h // 2, w // 2)


def to_layout(x, layout):
    """(N, H, W) -> (N, C, h, w): C = 1 for "full", 4 for "quadrants" (split)."""
    n, h, w = x.shape
    if layout == "full":
        return x[:, None]
    if layout == "quadrants":
        if h % 2 or w % 2:
            raise ValueError(f"quadrants layout needs even frame sides, got {h}x{w}")
        return split(x)
    raise ValueError(f"layout must be full or quadrants, not {layout!r}")


def layout_shape(frame_shape, layout, flux_channel=False):
    """(C, h, w) of the network input for frames of shape (H, W), with the flux plane or not."""
    h, w = frame_shape
    c, h, w = (1, h, w) if layout == "full" else (4, h // 2, w // 2)
    return (c + bool(flux_channel), h, w)


def pupil_indices(valid_pixels, frame_shape, layout):
    """Flat indices into the 1 x h x w output of the last conv that the pupil-mask layer keeps,
    sorted (row-major, so the gather walks memory forward), int64.
    "full": the union of the four pupils' valid detector pixels, used as they are.
    "quadrants": each pupil's pixels moved into its quadrant's local coordinates; the union over the
    four quadrants (equal sets when the pupil images are placed symmetrically)."""
    h, w = frame_shape
    flat = np.asarray(valid_pixels, dtype=np.int64).ravel()
    if layout == "full":
        return np.unique(flat)
    if layout == "quadrants":
        r, c = np.divmod(flat, w)
        return np.unique((r % (h // 2)) * (w // 2) + (c % (w // 2)))
    raise ValueError(f"layout must be full or quadrants, not {layout!r}")
