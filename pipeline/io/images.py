"""Camera images of a recording: decoding a message into pixels, and the one check of an
image's size against the calibration.

`decode_image` takes a deserialized ``sensor_msgs/msg/Image`` (mono8, mono16, honouring
``step`` and ``is_bigendian``) or ``CompressedImage`` (lossless PNG) and gives a 2-D array,
a view of the message bytes where the layout allows. `check_image_size` is the rule "every
image has the calibration's width x height" (docs/config.md), used by every place that checks
it: ``estimate_nominal`` and ``measure_frames`` (`pipeline.workflow`), the measurement engine
(`pipeline.measure`) and ``insar-baseline validate``. Reading the messages is
`pipeline.io.bags`' (the facade).
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.errors import InputError
from pipeline.io.checks import recording_label
from pipeline.io.messages import COMPRESSED_IMAGE_TYPE, IMAGE_TYPE, stamp_ns

__all__ = ["decode_image", "check_image_size"]


def decode_image(msg, msgtype: str, *, bag="<bag>", topic="<topic>") -> np.ndarray:
    """Decode a mono image message into a 2-D array.

    Parameters
    ----------
    msg : deserialized ``sensor_msgs/msg/Image`` or ``CompressedImage``
    msgtype : str
        Its type name.
    bag, topic : str, optional
        Named in errors.

    Returns
    -------
    numpy.ndarray, (height, width) uint8 or uint16, native byte order
        Row padding (``step``) removed, ``is_bigendian`` honoured.

    Raises
    ------
    InputError
        For encodings other than mono8/mono16, formats other than png, and sizes
        inconsistent with ``step``/``height``.
    """
    where = f"topic {topic} stamp {stamp_ns(msg)}"
    if msgtype == IMAGE_TYPE:
        enc = msg.encoding
        if enc == "mono8":
            bpp, dt = 1, np.dtype(np.uint8)
        elif enc == "mono16":
            bpp, dt = 2, np.dtype(">u2" if msg.is_bigendian else "<u2")
        else:
            raise InputError(bag, where, enc, "unsupported image encoding (ICD: mono8 or mono16)")
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        data = np.frombuffer(msg.data, dtype=np.uint8)
        if step < w * bpp or data.size < step * h:
            raise InputError(
                bag,
                where,
                {"width": w, "height": h, "step": step, "data bytes": int(data.size)},
                "image size inconsistent with step",
            )
        rows = data[: step * h].reshape(h, step)[:, : w * bpp]
        img = np.ascontiguousarray(rows).view(dt)
        return img if bpp == 1 else img.astype(np.uint16, copy=False)
    if msgtype == COMPRESSED_IMAGE_TYPE:
        fmt = msg.format
        if "png" not in fmt.lower():
            raise InputError(bag, where, fmt, "unsupported compressed format (ICD: lossless png)")
        img = cv2.imdecode(np.frombuffer(msg.data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(bag, where, fmt, "PNG data cannot be decoded")
        if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
            raise InputError(
                bag, where, f"{fmt} {img.dtype} {img.shape}", "PNG is not a single-channel 8- or 16-bit image"
            )
        return img
    raise InputError(bag, f"topic {topic}", msgtype, "not an image message type")


def check_image_size(bags, topic, stamp_ns, image, cal, calibration_file=None) -> None:
    """InputError when an image's size differs from the calibration's width x height.

    Parameters
    ----------
    bags : path-like or sequence of path-like, or None
        The recording's parts, named as the file of the error.
    topic : str or None
        The image topic; ``stamp_ns``: the image's stamp (int, or None).
    image : (H, W) array
    cal : a side's calibration (``cal.camera.width``, ``cal.camera.height``)
    calibration_file : path-like, optional
        Named in the problem.
    """
    cam = cal.camera
    if tuple(image.shape) != (cam.height, cam.width):
        where = f"topic {'<image topic>' if topic is None else topic}"
        where += "" if stamp_ns is None else f" stamp {int(stamp_ns)}"
        of = "" if calibration_file is None else f" {calibration_file}"
        raise InputError(
            "<recording>" if bags is None else recording_label(bags),
            f"{where} image size (width, height)",
            tuple(image.shape[::-1]),
            f"differs from the calibration{of} (camera.width x camera.height = {cam.width} x {cam.height})",
            "check the calibration file and the image topic of this side",
        )
