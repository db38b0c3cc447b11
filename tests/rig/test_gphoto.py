"""The gphoto2 backend's no-camera path (CI machines have no camera attached)."""

import pytest
from btfrig.rig.gphoto import GphotoCamera, NoCameraError, nearest_speed


@pytest.mark.timeout(60)
def test_no_camera_attached_is_a_clear_error(tmp_path):
    cam = GphotoCamera()
    assert cam.detect() == []
    with pytest.raises(NoCameraError, match="no camera attached") as ei:
        cam.capture(0.01, tmp_path / "x.cr2")
    assert "camera (gphoto2)" in str(ei.value)
    assert not list(tmp_path.iterdir())                     # nothing written


def test_model_filter_named_in_error():
    with pytest.raises(NoCameraError, match="no camera matching 'EOS' attached"):
        GphotoCamera(model="EOS").connect()


def test_nearest_shutter_speed():
    choices = ["bulb", "30", "1", "0.5", "1/4", "1/60", "1/125", "1/4000"]
    assert nearest_speed(choices, 0.01) == "1/125"
    assert nearest_speed(choices, 0.3) == "1/4"
    assert nearest_speed(choices, 100.0) == "30"
