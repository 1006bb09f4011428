"""The policy in a process of its own, so a real-time control loop never waits on PyTorch.

``InferenceProcess`` starts a Python child process (``main`` of this module) and talks to
it over two private pipes: the policy (a ``Policy`` or any picklable object with ``query``, or a
policy folder the child loads itself) goes first, then one message per query. The child runs
PyTorch with its own threads and its own GIL; the caller's loop only sends observations and polls
for chunks. Nothing is re-imported from the caller's ``__main__`` (a plain subprocess, not
``multiprocessing``), so scripts and notebooks need no ``if __name__ == "__main__"`` guard.

Messages are pickled, between this process and its own child only (no file is unpickled). The
child ignores Ctrl-C (the control loop handles it and stops the child) and exits when its pipe
closes, so it never outlives the runtime.
"""

from __future__ import annotations

import os
import pickle
import queue
import signal
import subprocess
import sys
import threading
import time
import traceback
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np
import torch

from dwamlib.policy import Policy

_CHILD = "import sys; from dwamlib.deploy.inference import main; sys.exit(main(sys.argv[1:]))"


class InferenceError(RuntimeError):
    """A query failed, stalled, or the inference process could not start or died."""


def default_threads() -> int:
    """All cores but one: one stays with the control loop."""
    return max(1, (os.cpu_count() or 2) - 1)


def _send(conn: Connection, msg) -> None:
    conn.send_bytes(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))


def _recv(conn: Connection):
    return pickle.loads(conn.recv_bytes())


class InferenceProcess:
    """A policy answering queries in a child process.

    ``submit`` sends a query and returns its id at once; ``poll`` returns the answered queries
    (id, chunk, compute s, round trip s) without blocking; a query that raised comes back as an
    ``InferenceError``. ``close`` stops the child: asks, then terminates, then kills.
    """

    def __init__(self, policy, *, threads: int | None = None, seed: int | None = None):
        self.threads = threads or default_threads()
        self.seed = seed
        self._policy = policy
        self._proc: subprocess.Popen | None = None
        self._out: Connection | None = None  # to the child
        self._in: Connection | None = None  # from the child
        self._sent: dict[int, float] = {}
        self._next = 0
        # queries go out through a writer thread: a child that stops reading (hung) can fill the
        # pipe, and ``submit`` must never block the control loop on it
        self._outbox: queue.SimpleQueue | None = None
        self._writer: threading.Thread | None = None
        self._write_error: str | None = None

    # lifecycle ---------------------------------------------------------------------------------
    def start(self, timeout: float = 120.0) -> InferenceProcess:
        """Start the child, send it the policy, wait until it is ready (loaded)."""
        src = self._policy
        try:
            blob = pickle.dumps(
                str(src) if isinstance(src, (str, os.PathLike)) else src,
                protocol=pickle.HIGHEST_PROTOCOL,
            )
        except Exception as e:
            raise InferenceError(
                f"the policy runs in its own process and could not be sent there "
                f"({type(src).__name__}: {type(e).__name__}: {e}); pass a Policy, a policy "
                "folder, or another picklable object with a query() method"
            ) from e
        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()
        env = dict(os.environ)
        # the child finds what this process imports (dwamlib, and the module of a custom policy)
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        cmd = [sys.executable, "-c", _CHILD, str(to_child_r), str(from_child_w)]
        cmd += [str(self.threads), "" if self.seed is None else str(self.seed)]
        self._proc = subprocess.Popen(cmd, pass_fds=(to_child_r, from_child_w), env=env)
        os.close(to_child_r)
        os.close(from_child_w)
        self._out = Connection(to_child_w, readable=False)
        self._in = Connection(from_child_r, writable=False)
        try:
            self._out.send_bytes(blob)
        except OSError:  # the child died before it read the policy (its error output is above)
            self._proc.wait(timeout)
            self.close()
            raise InferenceError(
                f"the inference process ended while starting (exit code {self.exitcode})"
            ) from None
        try:
            kind, _, payload, _ = self._get(timeout, "start")
        except BaseException:
            self.close()
            raise
        if kind == "error":
            self.close()
            raise InferenceError(f"the inference process could not load the policy: {payload}")
        self._outbox, self._write_error = queue.SimpleQueue(), None
        self._writer = threading.Thread(target=self._write_loop, args=(self._outbox, self._out))
        self._writer.daemon = True
        self._writer.start()
        return self

    def _write_loop(self, outbox: queue.SimpleQueue, conn: Connection) -> None:
        while (msg := outbox.get()) is not None:
            try:
                _send(conn, msg)
            except (OSError, ValueError, EOFError) as e:  # the child is gone or closed
                self._write_error = type(e).__name__
                return

    def close(self, grace: float = 2.0, tick=None, period: float = 0.05) -> None:
        """Stop the child (returns within about 2 grace seconds even if it hangs). ``tick`` is
        called every ``period`` s while it waits (the runtime holds the robot with it)."""
        if self._proc is None:
            return
        if self._outbox is not None:  # the writer sends the child its stop, then ends
            self._outbox.put(None)
            self._outbox = None
        if self._out is not None and self._writer is None:
            try:
                _send(self._out, None)
            except (OSError, ValueError):
                pass
        for stop in (None, self._proc.terminate, self._proc.kill):
            if stop is not None:
                stop()
            if self._exited_within(grace / 4 if stop is None else grace, tick, period):
                break
        if self._writer is not None:  # unblocked: the child is gone, its pipe broken
            self._writer.join(timeout=grace)
            self._writer = None
        for c in (self._out, self._in):
            if c is not None:
                c.close()
        self._out = self._in = None

    def _exited_within(self, seconds: float, tick, period: float) -> bool:
        if tick is None:
            try:
                self._proc.wait(seconds)
                return True
            except subprocess.TimeoutExpired:
                return False
        t_end = time.perf_counter() + seconds
        while self._proc.poll() is None:
            if time.perf_counter() > t_end:
                return False
            tick()
            time.sleep(period)
        return True

    def __enter__(self) -> InferenceProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def exitcode(self) -> int | None:
        return None if self._proc is None else self._proc.poll()

    # queries -----------------------------------------------------------------------------------
    def submit(self, images, state, motion, instruction: str, kwargs: dict | None = None) -> int:
        """Send a query (``Policy.query`` arguments); returns its id at once (a writer thread
        sends it, so a hung child never blocks the caller)."""
        if self._out is None or self._outbox is None:
            raise InferenceError("the inference process is not running: start() it first")
        rid = self._next
        self._next += 1
        if self._write_error is not None or not self.alive:  # the child is gone
            raise InferenceError(
                f"the inference process is gone (exit code {self.exitcode}): "
                f"{self._write_error or 'not running'}"
            )
        self._sent[rid] = time.perf_counter()
        self._outbox.put((rid, images, state, motion, instruction, kwargs or {}))  # never blocks
        return rid

    def poll(self) -> list[tuple[int, np.ndarray, float, float]]:
        """Answered queries: (id, chunk, compute s, round trip s). Never blocks."""
        out = []
        try:
            while self._in is not None and self._in.poll(0):
                out.append(self._answer(_recv(self._in)))
        except (EOFError, OSError) as e:  # the child died: one error type for every way
            raise InferenceError(
                f"the inference process is gone (exit code {self.exitcode}): {type(e).__name__}"
            ) from None
        return out

    def wait(self, rid: int, timeout: float) -> tuple[np.ndarray, float, float]:
        """Block until query ``rid`` is answered: (chunk, compute s, round trip s)."""
        t_end = time.perf_counter() + timeout
        while True:
            r, chunk, compute, rtt = self._answer(
                self._get(max(0.0, t_end - time.perf_counter()), f"query {rid}")
            )
            if r == rid:
                return chunk, compute, rtt

    def _get(self, timeout: float, what: str):
        t_end = time.perf_counter() + timeout
        while not self._in.poll(0.05):
            if not self.alive:
                raise InferenceError(
                    f"the inference process ended (exit code {self.exitcode}) during {what}"
                )
            if time.perf_counter() > t_end:
                raise InferenceError(f"no answer from the inference process in {timeout:.0f} s")
        try:
            return _recv(self._in)
        except EOFError:
            raise InferenceError(f"the inference process closed its pipe during {what}") from None

    def _answer(self, msg) -> tuple[int, np.ndarray, float, float]:
        kind, rid, payload, t_done = msg
        if kind == "error":
            raise InferenceError(f"inference failed: {payload}")
        chunk, compute = payload
        return rid, chunk, compute, t_done - self._sent.pop(rid)


def _serve(conn_in: Connection, conn_out: Connection, threads: int, seed: int | None) -> None:
    torch.set_num_threads(threads)
    try:
        policy = pickle.loads(conn_in.recv_bytes())
        if isinstance(policy, str):
            policy = Policy.load(Path(policy))
        generator = None if seed is None else torch.Generator().manual_seed(seed)
    except Exception as e:
        _send(conn_out, ("error", -1, f"{type(e).__name__}: {e}\n{traceback.format_exc()}", 0.0))
        return
    _send(conn_out, ("ready", -1, None, time.perf_counter()))
    while True:
        try:
            msg = _recv(conn_in)
        except (EOFError, OSError):  # the runtime is gone
            return
        if msg is None:
            return
        rid, images, state, motion, instruction, kw = msg
        t0 = time.perf_counter()
        try:
            chunk = policy.query(images, state, motion, instruction, generator=generator, **kw)
            t1 = time.perf_counter()
            _send(conn_out, ("chunk", rid, (np.asarray(chunk), t1 - t0), t1))
        except Exception as e:
            _send(conn_out, ("error", rid, f"{type(e).__name__}: {e}", time.perf_counter()))


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the control loop's to handle
    r, w, threads, seed = argv
    conn_in, conn_out = Connection(int(r), writable=False), Connection(int(w), readable=False)
    try:
        _serve(conn_in, conn_out, int(threads), int(seed) if seed else None)
    except (BrokenPipeError, EOFError):
        pass
    return 0
