"""One check per input rule (pipeline.io.checks, pipeline.io.images.check_image_size): the
readers, the plan and validate give the same problem for the same input."""

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.io.bags import iter_images, list_topics, read_ranges
from pipeline.io.checks import DAMAGED_FIX, TOPIC_TYPES, check_topics, recording_error, topic_problem, topic_problems
from pipeline.io.images import check_image_size
from pipeline.sim.bagwriter import BagWriter

T0 = 1_700_000_000 * 10**9


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    p = tmp_path_factory.mktemp("checks") / "rec.bag"
    with BagWriter(p, "ros1") as w:
        w.add_image("/cam1/image_raw", T0, np.zeros((4, 6), np.uint8))
        w.add_range("/lrf1/range", T0, 1.0, 0.1, 10.0)
    return w.paths


def _flight(bags, **topics):
    t = {
        "ant1": {"image": "/cam1/image_raw", "range": "/lrf1/range"},
        "ant2": {"image": "/cam2/image_raw", "range": "/lrf2/range"},
    }
    for key, v in topics.items():
        side, kind = key.split("_")
        t[side][kind] = v
    return SimpleNamespace(bags=bags, topics={s: SimpleNamespace(**v) for s, v in t.items()})


@pytest.mark.parametrize(
    "kind, topic, words",
    [
        ("range", "/lrf9/range", "topic not in the recording; available: /cam1/image_raw"),
        ("range", "/cam1/image_raw", "wrong message type sensor_msgs/msg/Image, expected sensor_msgs/msg/Range"),
        ("image", "/lrf1/range", "wrong message type sensor_msgs/msg/Range, expected sensor_msgs/msg/Image or "),
    ],
)
def test_readers_and_plan_state_the_same_topic_rule(bag, kind, topic, words):
    problem, fix = topic_problem(list_topics(bag), topic, kind)
    assert words in problem
    with pytest.raises(InputError) as by_reader:
        if kind == "image":
            list(iter_images(bag, topic))
        else:
            read_ranges(bag, topic)
    assert (by_reader.value.problem, by_reader.value.fix, by_reader.value.value) == (problem, fix, topic)
    assert by_reader.value.file == str(bag[0]) and by_reader.value.field == f"topic {topic}"
    # the plan: all four topics (ant2's exist in no bag here: ant1's come first)
    flight = _flight(bag, **{f"ant1_{kind}": topic})
    with pytest.raises(InputError) as by_plan:
        check_topics(flight, "flight.yaml")
    assert (by_plan.value.problem, by_plan.value.field, by_plan.value.file) == (
        problem,
        f"topics.ant1.{kind}",
        "flight.yaml",
    )


def test_plan_names_it_from_the_plan_module_too():
    from pipeline.workflow import plan

    assert plan.check_topics is check_topics and plan.topic_problems is topic_problems
    assert plan.TOPIC_TYPES is TOPIC_TYPES


def test_topic_without_messages_and_mixed_types():
    avail = {"/c": ("sensor_msgs/msg/Image", 0), "/m": (None, 4)}
    assert topic_problem(avail, "/c", "image")[0].startswith("topic has no messages")
    assert "differs between the parts" in topic_problem(avail, "/m", "image")[0]
    assert topic_problem({"/c": ("sensor_msgs/msg/CompressedImage", 1)}, "/c", "image") is None


def test_one_image_size_check_everywhere():
    cal = SimpleNamespace(camera=SimpleNamespace(width=640, height=240))
    check_image_size(["a.bag"], "/c", T0, np.zeros((240, 640), np.uint8), cal)
    with pytest.raises(InputError) as ei:
        check_image_size(["a.bag", "b.bag"], "/c", T0, np.zeros((240, 320), np.uint8), cal, "cal.yaml")
    assert str(ei.value).startswith(
        f"a.bag, b.bag: topic /c stamp {T0} image size (width, height) = (320, 240): "
        "differs from the calibration cal.yaml (camera.width x camera.height = "
        "640 x 240)"
    )
    # the measurement engine applies the same rule to the frames it is given
    from pipeline.measure import measure_segment

    side = SimpleNamespace(camera=cal.camera, leds_tgt=np.zeros((3, 3)))
    with pytest.raises(InputError, match=f"stamp {T0} image size .* = \\(320, 240\\)"):
        measure_segment(
            [(T0, np.zeros((240, 320), np.uint8))], np.zeros(1), np.full(1, np.nan), np.full(1, np.nan), side
        )


def test_one_error_form_for_an_unreadable_recording():
    err = recording_error(["a.bag", "b.bag"], "topic /c", "message after stamp 5", ValueError("bad chunk"))
    assert str(err) == (
        "a.bag, b.bag: topic /c = 'message after stamp 5': cannot read the recording: "
        f"ValueError: bad chunk (fix: {DAMAGED_FIX})"
    )
    assert "cannot open the recording" in str(recording_error("a.bag", "bags", ["a.bag"], OSError("x"), "open"))
