"""Quadric decimation of marching-cubes chunks in a second process.

fast-simplification holds Python's lock, so a thread gives nothing: a worker process
decimates one chunk while this one runs marching cubes on the next. The worker is this
file run as a script by the same Python; it imports only numpy and fast-simplification.
Arrays travel over its pipes in numpy's .npy format, so results are bit-identical to
decimating in this process.

Anything that stops the worker (it cannot start, it dies, a pipe breaks) makes the
client give back ``None``; the caller then decimates in its own process.
"""

from __future__ import annotations

import os
import queue
import subprocess
import sys
import threading

import numpy as np

AGG = 8  # fast-simplification's aggressiveness: twice as fast as 7 at the same error


def simplify(verts: np.ndarray, faces: np.ndarray, reduction: float):
    """One chunk, its open borders kept so the next chunk still welds onto it."""
    import fast_simplification

    v, f = fast_simplification.simplify(verts, faces, target_reduction=reduction, agg=AGG,
                                        preserve_border=True)
    return v, np.ascontiguousarray(f, dtype=np.int32)


def _write(stream, *arrays):
    for a in arrays:
        a = np.ascontiguousarray(a)
        stream.write(f"{a.dtype.str} {' '.join(map(str, a.shape))}\n".encode())
        stream.write(a.reshape(-1).view(np.uint8).data if a.size else b"")
    stream.flush()


def _read(stream, n: int):
    """``n`` arrays as ``_write`` wrote them (a pipe cannot seek, so no np.load)."""
    out = []
    for _ in range(n):
        line = stream.readline()
        if not line.endswith(b"\n"):
            raise EOFError("the stream ended" + (" inside a header" if line else ""))
        line = line.split()
        dtype, shape = np.dtype(line[0].decode()), tuple(int(k) for k in line[1:])
        buf = bytearray(dtype.itemsize * int(np.prod(shape, dtype=np.int64)))
        view, got = memoryview(buf), 0
        while got < len(buf):
            k = stream.readinto(view[got:])
            if not k:
                raise EOFError("the stream ended inside an array")
            got += k
        out.append(np.frombuffer(buf, dtype).reshape(shape))
    return out


HELLO = b"facetissue decimation 1\n"  # the worker's first line: it is this file, running
WAIT = 120.0  # seconds a chunk may take before its worker counts as hung
HELLO_WAIT = 30.0  # seconds the worker may take to start (numpy imported)


def serve(stdin, stdout) -> None:
    """The worker's loop: b"D" and (verts, faces, reduction) in, (verts, faces) out."""
    stdout.write(HELLO)
    stdout.flush()
    while stdin.read(1) == b"D":
        verts, faces, reduction = _read(stdin, 3)
        _write(stdout, *simplify(verts, faces, float(reduction[0])))


class DecimationWorker:
    """One worker process; ``submit`` queues a chunk, ``result`` gives results in order."""

    def __init__(self):
        self.proc = None
        self._results: queue.Queue = queue.Queue()
        self._sent = 0
        self._taken = 0
        self._greeted = threading.Event()
        import fast_simplification  # its folder goes on the worker's path

        paths = [os.path.dirname(os.path.dirname(m.__file__)) for m in (fast_simplification, np)]
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(paths + [p for p in [env.get("PYTHONPATH")] if p])
        if not os.path.basename(sys.executable).lower().startswith("python"):
            return  # an embedding whose executable is not Python (Blender itself): here
        try:
            self.proc = subprocess.Popen([sys.executable, "-s", __file__], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, env=env)
        except OSError:  # no Python executable to run (an embedded build): decimate here
            self.proc = None
            return
        self._reader = threading.Thread(target=self._read_results, args=(self.proc.stdout,),
                                        daemon=True)
        self._reader.start()

    def _read_results(self, stdout):
        if stdout.readline() != HELLO:  # not our worker (or it failed to start)
            self._results.put(None)
            return
        self._greeted.set()
        try:
            while True:
                self._results.put(_read(stdout, 2))
        except (ValueError, OSError, EOFError):  # the worker ended: its stream is cut
            self._results.put(None)

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def submit(self, verts: np.ndarray, faces: np.ndarray, reduction: float) -> bool:
        # a process that never said it is the worker would never read what is sent
        if not self.alive or not self._greeted.wait(timeout=HELLO_WAIT):
            self.close()
            return False
        try:
            self.proc.stdin.write(b"D")
            _write(self.proc.stdin, verts, faces, np.array([reduction], np.float64))
        except (BrokenPipeError, OSError):
            self.close()
            return False
        self._sent += 1
        return True

    @property
    def waiting(self) -> int:
        """Chunks sent whose results are not taken yet."""
        return self._sent - self._taken

    def ready(self) -> bool:
        return not self._results.empty()

    def result(self):
        """The next chunk's (verts, faces), or None when the worker has died."""
        if self._taken >= self._sent:
            raise RuntimeError("no chunk was sent")  # a slip in the caller, not the data
        try:
            got = self._results.get(timeout=WAIT)
        except queue.Empty:  # hung: ended, and the chunks are decimated here
            got = None
        if got is None:
            self._results.put(None)  # every later result fails the same way
            self.close()
            return None
        self._taken += 1
        return got[0], got[1]

    def close(self):
        if self.proc is None:
            return
        proc, self.proc = self.proc, None
        try:
            proc.stdin.close()  # the worker ends at the end of its input
        except BrokenPipeError:
            pass
        try:
            proc.wait(timeout=2)
        except subprocess.TimeoutExpired:  # busy with a chunk no one will take (cancelled)
            proc.kill()
            proc.wait()
        self._reader.join(timeout=5)  # a stray child may hold the pipe: the thread is a daemon
        proc.stdout.close()


if __name__ == "__main__":
    serve(sys.stdin.buffer, sys.stdout.buffer)
