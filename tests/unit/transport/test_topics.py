"""The topic table itself: unique keys, sane rates and QoS, a codec for every payload type."""
import pytest

from mmbev.core.sensors import CAMERAS, LIDAR
from mmbev.transport import messages
from mmbev.transport import topics


def test_keys_unique_and_under_robot_root():
    keys = [t.key("ego") for t in topics.TOPICS.values()]
    assert len(keys) == len(set(keys))
    assert all(k.startswith("mmbev/ego/") and "*" not in k and not k.endswith("/") for k in keys)
    # no topic key is a prefix-match of a wildcard family it does not belong to
    for t in topics.TOPICS.values():
        assert t.name == t.name.strip("/") and "//" not in t.name


def test_rates_and_qos_are_sane():
    for t in topics.TOPICS.values():
        assert t.rate_hz is None or 0 < t.rate_hz <= 1000, t
        assert t.queue in topics.QUEUES and t.congestion in topics.CONGESTION and t.priority in topics.PRIORITIES
        assert (t.depth == 1) if t.queue == "latest" else (t.depth >= 2), t
        if t.queue == "fifo":  # a queue that may drop is no queue: FIFO topics block
            assert t.congestion == "block", t
    for cam in CAMERAS:
        assert topics.camera_topic(cam).rate_hz == 12.0 and topics.camera_topic(cam).congestion == "drop"
    assert topics.lidar_topic(LIDAR).rate_hz == 20.0
    assert topics.topic("sensor/ego").rate_hz >= 50.0
    # the mandatory set outranks everything else
    mandatory = topics.topic("detections/mandatory")
    assert mandatory.priority == "real_time"
    assert all(t.priority != "real_time" for t in topics.TOPICS.values() if t is not mandatory)


def test_every_payload_type_has_a_codec_and_late_joiner_topics_are_queryable():
    assert {t.payload for t in topics.TOPICS.values()} <= set(messages.CODECS)
    for name in ("plan", "criticality", "config", "calibration", "detections", "detections/mandatory"):
        assert topics.topic(name).queryable, name
    assert not topics.topic("config/update").queryable


def test_lookups_and_wildcards():
    assert topics.key("plan", "robot7") == "mmbev/robot7/plan"
    assert topics.group_key("sensor/camera") == "mmbev/ego/sensor/camera/*"
    assert len(topics.group_topics("sensor/camera")) == len(CAMERAS)
    assert topics.topic_of_key("mmbev/ego/sensor/camera/CAM_BACK") is topics.camera_topic("CAM_BACK")
    assert topics.alive_key("sync") == "mmbev/ego/alive/sync"
    assert topics.service_of_alive_key("mmbev/ego/alive/sync") == "sync"
    with pytest.raises(KeyError, match="unknown topic"):
        topics.topic("sensor/radar")
    with pytest.raises(ValueError, match="robot id"):
        topics.key("plan", "ego/other")
    with pytest.raises(ValueError, match="unknown service"):
        topics.alive_key("nobody")
    with pytest.raises(KeyError):
        topics.topic_of_key("mmbev/other/plan")


def test_queue_policies_live_in_the_table_only():
    """Every SUBSCRIPTIONS line names a real service and topic; the most specific line wins; and no service
    spells a queue or a depth in its own code."""
    import re
    from pathlib import Path
    from mmbev.transport import topics as t
    for s in t.SUBSCRIPTIONS:
        assert s.service in t.SERVICES or s.service in ("*", "up"), s
        assert any(t._topic_matches(s.topic, name) for name in t.TOPICS), s
        assert s.queue in t.QUEUES and (s.depth == t.SYNC_BACKLOG or s.depth >= 1), s
        assert set(s.modes) <= {"sync", "lockstep", "async"} and s.why, s
    assert t.subscription("sync", "sensor/lidar/LIDAR_TOP", "sync") == ("fifo", t.SYNC_BACKLOG)
    assert t.subscription("sync", "sensor/lidar/LIDAR_TOP", "async") == ("latest", 1)  # freshest wins
    assert t.subscription("sync", "sensor/camera/CAM_BACK", "async") == ("fifo", 16)
    assert t.subscription("fusion_head", "config/update") == ("latest", 1)  # the "*" line
    assert t.subscription("lidar_encoder", "feature/lidar") == (t.topic("feature/lidar").queue, 1)  # the table's own
    assert t.congestion("bundle", "sync") == "block" and t.congestion("bundle", "async") == "drop"
    services = Path(__file__).resolve().parents[3] / "services"
    spelled = [f"{p.relative_to(services)}:{n}" for p in services.glob("*/main.py")
               for n, line in enumerate(p.read_text().splitlines(), 1)
               if re.search(r"queue\s*=|depth\s*=|congestion\s*=", line)]
    assert spelled == []
