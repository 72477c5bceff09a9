"""The recording's data-section CRC: damage that keeps the records' framing is still found."""
import numpy as np

from perception import contract as C
from pipeline.recording import check_recording
from sim.recording import ImageMsg, JointStateMsg, RecordingWriter


def write(path):
    w = RecordingWriter(path, {"scenario": "crc", "seed": 0})
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    for k in range(20):
        w.write_message(JointStateMsg(0.01 * k, np.array([0.1, 0.01, 0.02, 0.03])))
        w.write_message(ImageMsg(0.01 * k, C.STEREO_IMAGE, C.STEREO_FRAME, img))
    w.close()
    return img


def test_an_intact_recording_passes_and_a_changed_pixel_is_corruption(tmp_path):
    path = tmp_path / "r.mcap"
    img = write(path)
    st = check_recording(path)
    assert not st.corrupt and not st.truncated and st.messages == 40
    data = bytearray(path.read_bytes())
    k = bytes(data).index(img.tobytes()[:64]) + 10  # inside the first image's pixels: framing untouched
    data[k] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    st = check_recording(bad)
    assert st.corrupt and any("CRC" in p for p in st.problems)
    assert st.messages == 40  # every record still parses: only the checksum can tell
