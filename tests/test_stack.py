"""The local launcher brings all four services to ready and leaves nothing behind."""

from __future__ import annotations

import os
import time

import httpx
import pytest

from labpour.core.stack import Stack, StackError


def test_stack_up_serves_the_kit_endpoints(live_stack: Stack):
    for name in live_stack.config.services:
        url = live_stack.config.url(name)
        health = httpx.get(f"{url}/health")
        assert health.json()["service"] == name
        assert "server" not in health.headers  # a reply does not name the server software
        assert httpx.get(f"{url}/ready").status_code == 200
        assert "labpour_http_requests_total" in httpx.get(f"{url}/metrics").text
        schema = httpx.get(f"{url}/openapi.json").json()
        assert schema["info"]["title"] == f"LabPour {name}"
    assert set(live_stack.status()) == set(live_stack.config.services)


def test_stack_down_leaves_no_process(tmp_path):
    from tests.conftest import stack_on_free_ports

    stack = stack_on_free_ports(tmp_path)
    try:
        stack.up()
        pids = {name: stack.running_pid(name) for name in stack.config.services}
        assert all(pids.values())
    finally:
        started = time.monotonic()
        stack.down()
    for name, pid in pids.items():
        assert pid is not None
        assert not _exists(pid), f"{name} (pid {pid}) still running after down"
        assert not stack.pid_file(name).exists()
    assert time.monotonic() - started < 60


def test_a_service_that_fails_to_start_is_reported_with_its_log(tmp_path):
    from tests.conftest import stack_on_free_ports

    stack = stack_on_free_ports(tmp_path, {"vision": {"LABPOUR_VISION_PORT": "not-a-port"}})
    try:
        with pytest.raises(StackError, match="vision exited during start-up") as failed:
            stack.up()
        assert "last 40 lines" in str(failed.value)
    finally:
        stack.down()


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_the_repository_is_found_by_its_stack_file_wherever_the_module_lies(tmp_path, monkeypatch):
    from labpour.core.stack import REPO_ROOT, find_repo_root

    assert (REPO_ROOT / "stack.toml").is_file()
    deep = tmp_path / "site-packages" / "labpour" / "core"
    deep.mkdir(parents=True)
    (tmp_path / "stack.toml").write_text("")
    monkeypatch.delenv("LABPOUR_REPO_ROOT", raising=False)
    assert find_repo_root(deep) == tmp_path
    monkeypatch.setenv("LABPOUR_REPO_ROOT", str(deep))
    assert find_repo_root() == deep
