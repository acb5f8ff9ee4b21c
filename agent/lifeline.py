"""The launcher's lifeline: an agent started by a launcher stops when the launcher dies.

The launcher (``agent.demo.launcher.Fleet``) makes one pipe, keeps its write end (never
inherited by anything it starts) and passes the read end to each agent it starts, naming it
in :data:`ENV`. Nothing is ever written: when the launcher process ends, however it ends
(SIGKILL included), the kernel closes the write end and the agent reads end-of-file. The
agent then stops as on SIGTERM (store closed, summary written); a watchdog thread ends the
process after :data:`GRACE_S` if that shutdown hangs. No orphans, on any POSIX system, without
a death signal tied to the launcher's thread.
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)

ENV = "MAGICMAP_LIFELINE_FD"
GRACE_S = 30.0
EXIT_CODE = 3  # the watchdog's exit status when a shutdown overran GRACE_S


def make() -> tuple[int, int]:
    """``(read_fd, write_fd)``: the launcher keeps ``write_fd`` open for as long as it lives."""
    r, w = os.pipe()
    os.set_inheritable(w, False)
    return r, w


def child_env(read_fd: int) -> dict[str, str]:
    """What to add to an agent's environment (and pass ``read_fd`` in ``pass_fds``)."""
    return {ENV: str(read_fd)}


def watch(loop: asyncio.AbstractEventLoop, on_lost: Callable[[], None],
          grace_s: float = GRACE_S) -> bool:
    """If this process was given a lifeline, call ``on_lost()`` on ``loop`` when it breaks,
    and end the process ``grace_s`` later if it is still running. True when watching."""
    value = os.environ.pop(ENV, None)  # not passed on to anything this process starts
    if value is None:
        return False
    try:
        fd = int(value)
        os.fstat(fd)
    except (ValueError, OSError):
        log.warning("%s=%r is not an open file descriptor: not watching the launcher", ENV, value)
        return False
    os.set_blocking(fd, False)

    def readable() -> None:
        try:
            data = os.read(fd, 64)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if data:
            return  # the launcher never writes; ignore anything that is
        loop.remove_reader(fd)
        os.close(fd)
        log.warning("the launcher is gone: stopping (forced exit in %.0f s)", grace_s)
        timer = threading.Timer(grace_s, os._exit, (EXIT_CODE,))
        timer.daemon = True
        timer.start()
        on_lost()

    loop.add_reader(fd, readable)
    return True
