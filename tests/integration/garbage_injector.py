"""A hostile process for the runtime tests: puts malformed messages on one AV's message key.

``python garbage_injector.py RUN VICTIM WATCHERS --connect EP ...``: waits until the world's and
the WATCHERS' (comma-separated AV ids) liveliness tokens are present (so their subscriptions are
known), puts each payload of :data:`GARBAGE` once on ``itsobs/RUN/av/VICTIM/msg``, then declares
``itsobs/RUN/alive/tool/injector`` (the launcher starts the run only after it) and stays until
``ctl/stop`` or 60 s.  Prints the number of payloads put.
"""

import sys
import threading
import time

import msgpack
import numpy as np
import zenoh

from itsobs_mesh.runtime import codec
from itsobs_mesh.runtime.keys import Keys
from itsobs_mesh.runtime.session import Liveliness, make_config


def garbage(victim: str, dim: int) -> list[bytes]:
    ok = codec.AvMessage(1, victim, np.zeros(dim))
    good = msgpack.unpackb(codec.encode_av_message(ok), raw=False)

    def variant(**kw):
        d = dict(good)
        d.update(kw)
        return msgpack.packb(d, use_bin_type=True)

    return [
        b"\x00\x01 not msgpack at all \xff",
        msgpack.packb([1, 2, 3]),
        variant(v=codec.SCHEMA_VERSION + 1),  # unknown schema version
        variant(s="zz"),  # wrong sender for the key
        variant(k=10**6),  # far-future step
        variant(k=0),  # stale step
        variant(x={"d": "<f8", "s": [dim + 1], "b": np.zeros(dim + 1).tobytes()}),  # wrong shape
        variant(x={"d": "<f8", "s": [dim], "b": np.full(dim, np.nan).tobytes()}),  # NaN
    ]


def main(argv) -> int:
    run, victim, watchers, dim = argv[0], argv[1], argv[2].split(","), int(argv[3])
    connect = [argv[i + 1] for i, a in enumerate(argv) if a == "--connect"]
    keys = Keys(run)
    zenoh.init_log_from_env_or("error")
    stop = threading.Event()
    with zenoh.open(make_config((), connect)) as s:
        live = Liveliness(s, keys)
        sub = s.declare_subscriber(keys.all_ctl, lambda sample: stop.set())
        missing = live.wait_for({("world", "world"), *(("av", w) for w in watchers)}, 30.0)
        if missing:
            print(f"injector: never saw {missing}", file=sys.stderr)
            return 1
        payloads = garbage(victim, dim)
        for p in payloads:
            s.put(keys.msg(victim), p)
        print(len(payloads), flush=True)
        time.sleep(0.2)
        token = s.liveliness().declare_token(keys.alive("tool", "injector"))
        stop.wait(60.0)
        token.undeclare()
        sub.undeclare()
        live.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
