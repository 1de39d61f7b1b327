"""The Orin router's access-control policy against the topic table, the table's publishers against the services'
code, and the runtime's checks of the TLS files a profile names. (The policy as zenoh enforces it:
tests/deploy/test_zenoh_tls.py on loopback and tests/deploy/test_two_hosts.py across two network namespaces.)"""
import ast
import json
from pathlib import Path

import pytest

from mmbev.core.sensors import CAMERAS, LIDAR
from mmbev.transport import acl
from mmbev.transport import topics

REPO = Path(__file__).resolve().parents[3]


def _code_publishers() -> dict:
    """{topic name: {service}} from every `<node>.publisher(topics.<fn>(...))` call under services/<service>/."""
    found: dict = {}
    for path in sorted((REPO / "services").glob("*/*.py")):
        service = path.parent.name
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr == "publisher"):
                continue
            arg = node.args[0]
            assert isinstance(arg, ast.Call) and isinstance(arg.func, ast.Attribute), \
                f"{path}:{node.lineno}: a publisher of something this test cannot read: {ast.unparse(arg)}"
            fn = arg.func.attr
            if fn == "topic":
                assert isinstance(arg.args[0], ast.Constant), f"{path}:{node.lineno}: {ast.unparse(arg)}"
                names = [arg.args[0].value]
            elif fn == "lidar_topic":
                names = [topics.lidar_topic().name]
            elif fn == "camera_topic":
                names = [t.name for t in topics.group_topics("sensor/camera")]
            else:
                raise AssertionError(f"{path}:{node.lineno}: unknown topic helper {ast.unparse(arg)}")
            for name in names:
                found.setdefault(name, set()).add(service)
    return found


def test_the_table_names_who_publishes_each_topic_as_the_services_code_does():
    code = _code_publishers()
    assert code, "no publisher found under services/"
    for t in topics.TOPICS.values():
        assert t.publishers and set(t.publishers) <= set(topics.SERVICES) | {"up", "router"}, t
        if t.group == "status":  # heartbeat.StatusReporter: every service publishes its own status
            assert t.publishers == (t.name.split("/", 1)[1],), t
            continue
        assert set(t.publishers) - {"up"} == code.get(t.name, set()), (t.name, t.publishers, code.get(t.name))
    assert set(code) <= set(topics.TOPICS)
    assert topics.topic(f"sensor/lidar/{LIDAR}").publishers == ("ingest",) and len(CAMERAS) == 6


def test_shipped_orin_profile_holds_the_policy_the_table_gives(tmp_path):
    assert acl.check(), "configs/zenoh/orin.json5 drifted: run python -m mmbev.transport.acl --write"
    assert acl.main(["--check"]) == 0
    drifted = tmp_path / "orin.json5"
    drifted.write_text(acl.ORIN_JSON5.read_text().replace('"mmbev/*/bundle"', '"mmbev/*/feature/camera"'))
    assert not acl.check(drifted) and acl.main(["--check", "--file", str(drifted)]) == 1
    assert acl.write(drifted) and acl.check(drifted)
    with pytest.raises(ValueError, match="one generated access-control block"):
        drifted.write_text("{}")
        acl.check(drifted)


def _allowed(policy: dict, subject: str, message: str, flow: str, key: str) -> bool:
    """Whether an allow rule of `subject`'s policies matches (the policy has only allow rules on default deny, so
    that is zenoh's verdict); key expressions compared with zenoh's own intersection."""
    from zenoh import KeyExpr
    rules = {r["id"]: r for r in policy["rules"]}
    for p in policy["policies"]:
        if subject in p["subjects"]:
            for rid in p["rules"]:
                r = rules[rid]
                if message in r["messages"] and flow in r["flows"] and any(
                        KeyExpr(k).includes(KeyExpr(key)) for k in r["key_exprs"]):
                    return True
    return False


def test_laptop_may_publish_exactly_what_its_services_publish_and_read_everything():
    policy = acl.policy()
    assert policy["enabled"] and policy["default_permission"] == "deny"
    assert {r["permission"] for r in policy["rules"]} == {"allow"}
    mine = {t.name for t in topics.TOPICS.values() if set(t.publishers) & set(acl.LAPTOP_SERVICES)}
    assert {"bundle", "sensor/ego", "plan", "criticality", "config", "config/update", "calibration",
            "status/sync"} <= mine
    for t in topics.TOPICS.values():
        key = t.key("ego")
        assert _allowed(policy, "laptop", "put", "ingress", key) == (t.name in mine), t.name
        assert _allowed(policy, "laptop", "reply", "ingress", key) == (t.name in mine and t.queryable), t.name
        assert _allowed(policy, "laptop", "declare_subscriber", "ingress", key), t.name
        assert _allowed(policy, "laptop", "put", "egress", key), t.name
    for orin_only in ("feature/camera", "feature/lidar", "detections", "detections/mandatory", "status/fusion_head"):
        assert not _allowed(policy, "laptop", "put", "ingress", topics.key(orin_only, "robot7")), orin_only
    for service in topics.SERVICES:
        assert _allowed(policy, "laptop", "liveliness_token", "ingress", topics.alive_key(service)) == \
            (service in acl.LAPTOP_SERVICES), service
    assert not _allowed(policy, "laptop", "query", "ingress", "@/router/local")  # zenoh's admin space
    assert _allowed(policy, "orin-local", "put", "ingress", topics.key("feature/camera"))


# ------------------------------------------------------------------------------------------- TLS files

def _pem(path: Path, text="-----BEGIN CERTIFICATE-----\nMIIB\n-----END CERTIFICATE-----\n") -> Path:
    path.write_text(text)
    return path


def test_profile_tls_files_resolve_in_the_certificate_folder(tmp_path, monkeypatch):
    from mmbev.transport.runtime import ENV_CERTS, zenoh_config
    for name in ("ca.pem", "laptop.pem", "laptop.key"):
        _pem(tmp_path / name)
    monkeypatch.setenv(ENV_CERTS, str(tmp_path))
    tls = json.loads(zenoh_config("laptop").get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == str(tmp_path / "ca.pem")
    assert tls["connect_certificate"] == str(tmp_path / "laptop.pem")
    assert tls["connect_private_key"] == str(tmp_path / "laptop.key")
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    other = tmp_path / "other"
    other.mkdir()
    for name in ("ca.pem", "router.pem", "router.key"):
        _pem(other / name)
    tls = json.loads(zenoh_config("orin", certs=other).get_json("transport/link/tls"))  # the argument wins
    assert tls["listen_certificate"] == str(other / "router.pem") and tls["enable_mtls"] is True
    # an absolute name stays as it is
    tls = json.loads(zenoh_config("laptop", overrides={"transport/link/tls/root_ca_certificate": str(
        other / "ca.pem")}).get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == str(other / "ca.pem")
    # the one-host profile has no TLS and needs no folder
    monkeypatch.delenv(ENV_CERTS)
    assert json.loads(zenoh_config("workstation").get_json("transport/link/tls/root_ca_certificate")) is None


def test_missing_or_bad_tls_files_are_named(tmp_path, monkeypatch):
    from mmbev.transport.runtime import ENV_CERTS, zenoh_config
    monkeypatch.delenv(ENV_CERTS, raising=False)
    with pytest.raises(ValueError, match=r"root_ca_certificate of .*laptop.json5 is 'ca.pem'.*MMBEV_ZENOH_CERTS"):
        zenoh_config("laptop")
    with pytest.raises(FileNotFoundError, match="certificate folder .*nowhere"):
        zenoh_config("laptop", certs=tmp_path / "nowhere")
    _pem(tmp_path / "ca.pem")
    _pem(tmp_path / "laptop.pem")
    with pytest.raises(FileNotFoundError, match=r"laptop\.key not found \(transport.link.tls.connect_private_key"):
        zenoh_config("laptop", certs=tmp_path)
    (tmp_path / "laptop.key").write_text("not a key\n")
    with pytest.raises(ValueError, match=r"laptop\.key .* is not PEM"):
        zenoh_config("laptop", certs=tmp_path)
