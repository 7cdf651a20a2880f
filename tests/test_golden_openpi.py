"""openpi's resize_with_pad against what the harness sends (policies.remote.resize_with_pad).

tests/fixtures/golden/openpi holds openpi_client.image_tools.resize_with_pad(img, 224, 224)
(Physical-Intelligence/openpi 15a9616, the same file as PyPI openpi-client 0.1.2) on crops of
the golden render (tests/fixtures/golden/noise/input_256.png): square, wide, tall, odd sizes and
an image already 224x224. Tolerance: exact (both are PIL's bilinear resize and a zero pad).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

GOLDEN = Path(__file__).resolve().parent / "fixtures" / "golden"
META = json.loads((GOLDEN / "openpi" / "resize_with_pad.json").read_text(encoding="utf-8"))


def _png(path: Path) -> np.ndarray:
    return np.ascontiguousarray(cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1])


RENDER = _png(GOLDEN / "noise" / "input_256.png")


@pytest.mark.parametrize("name", sorted(META["cases"]))
def test_harness_resize_is_openpis(name):
    from policies.remote import resize_with_pad

    y0, y1, x0, x1 = META["crops"][name]
    want = _png(GOLDEN / "openpi" / META["cases"][name]["file"])
    assert hashlib.sha256(want.tobytes()).hexdigest() == META["cases"][name]["sha256"]
    got = resize_with_pad(np.ascontiguousarray(RENDER[y0:y1, x0:x1]), META["size"])
    assert got.shape == want.shape and got.dtype == np.uint8
    np.testing.assert_array_equal(got, want)


def test_one_image_at_a_time_is_openpis_batch():
    from policies.remote import resize_with_pad

    out = np.stack([resize_with_pad(np.ascontiguousarray(RENDER[a:b, c:d]), META["size"])
                    for a, b, c, d in META["batch"]["crops"]])
    assert hashlib.sha256(out.tobytes()).hexdigest() == META["batch"]["sha256"]
