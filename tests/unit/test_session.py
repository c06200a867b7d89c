"""session.use_client_threads: Zenoh's thread pools of a client process, set unless the user chose their own."""

import os

from itsobs_mesh.runtime import session


def test_client_processes_get_one_zenoh_worker_unless_already_chosen(monkeypatch):
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)  # restored after the test
    session.use_client_threads(session.make_config([], ["tcp/127.0.0.1:7447"]))  # a peer: untouched
    assert "ZENOH_RUNTIME" not in os.environ
    client = session.zenoh.Config.from_json5(
        session.json.dumps(session.default_config(connect=["tcp/127.0.0.1:7447"], mode="client")))
    session.use_client_threads(client)
    assert os.environ["ZENOH_RUNTIME"] == session.CLIENT_ZENOH_RUNTIME
    monkeypatch.setenv("ZENOH_RUNTIME", "(rx: (worker_threads: 3))")
    session.use_client_threads(client)
    assert os.environ["ZENOH_RUNTIME"] == "(rx: (worker_threads: 3))"
