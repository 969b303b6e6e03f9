"""Processes under torchrun: the rank of this one, the number of them, and their meeting points.

Training shares each batch among the ranks (``train``); a scene shares its windows (``scene``).
Outside torchrun (no ``WORLD_SIZE`` above 1) every function here is a no-op for one process.

torchrun's variables are checked before any work (``launch``), each error naming the variable.
The processes meet at ``MASTER_ADDR:MASTER_PORT`` in a key-value store (torch's ``TCPStore``)
and then form torch's process group (NCCL where CUDA is available, else gloo). Every wait
here is a Python loop of short store calls: a signal reaches the waiting process at once (a
wait inside torch's C++ does not see one until it returns, and torchrun then kills the process
after 30 s), and the meeting is bounded by ``NPSR_RENDEZVOUS_TIMEOUT`` seconds. A process that
ends early tells the others through the store (``leave``), so that one line, rank 0's, says why.
"""
from __future__ import annotations

import os
import pickle
import re
import socket
import time
from dataclasses import dataclass
from datetime import timedelta

from npsr.errors import NpsrError

TIMEOUT_ENV = "NPSR_RENDEZVOUS_TIMEOUT"  # seconds the processes have to meet
JOIN_SECONDS = 120.0
MAX_WORLD = 65536
SETTLE_SECONDS = 10.0  # how long a rank other than 0 that ends early waits for rank 0 to say why
POLL = 0.02            # seconds between two looks at the store
COLLECTIVE = timedelta(minutes=30)  # torch's own default for the collectives of training


@dataclass(frozen=True)
class Launch:
    """torchrun's description of this process: ``rank`` of ``world`` (``local_rank`` on its machine),
    meeting the others at ``addr``:``port`` within ``timeout`` seconds."""
    rank: int
    world: int
    local_rank: int
    addr: str
    port: int
    timeout: float
    problem: str = ""  # a bad NPSR_RENDEZVOUS_TIMEOUT under torchrun: said once the processes have met


def _env_int(name: str, low: int, high: int, why: str = "") -> int | None:
    """$name as an integer in [low, high], None if unset or empty; anything else is an NpsrError."""
    text = os.environ.get(name, "").strip()
    if not text:
        return None
    if not re.fullmatch(r"[0-9]{1,12}", text) or not low <= int(text) <= high:
        raise NpsrError(f"{name} must be an integer from {low} to {high}{why}, got {os.environ[name]!r}")
    return int(text)


def _timeout() -> float:
    text = os.environ.get(TIMEOUT_ENV, "").strip()
    if not text:
        return JOIN_SECONDS
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 < value <= 86400:  # NaN fails too
        raise NpsrError(f"{TIMEOUT_ENV} must be a number of seconds above 0 and at most 86400, got {os.environ[TIMEOUT_ENV]!r}")
    return value


def launch() -> Launch | None:
    """torchrun's variables, checked: None for one process (``WORLD_SIZE`` unset, empty or 1, when
    the others are not read), else the ``Launch``. ``RANK`` must be below ``WORLD_SIZE``, and
    ``MASTER_ADDR`` and ``MASTER_PORT`` must be set, as torchrun sets them."""
    world = _env_int("WORLD_SIZE", 1, MAX_WORLD)
    if world is None:
        return None
    below = f" (below WORLD_SIZE, {world})"
    rank = _env_int("RANK", 0, world - 1, below)
    local = _env_int("LOCAL_RANK", 0, world - 1, below)
    if world == 1:
        return None
    if rank is None:
        raise NpsrError(f"WORLD_SIZE is {world} but RANK is not set: start the processes with torchrun, "
                        "or unset WORLD_SIZE for one process")
    addr = os.environ.get("MASTER_ADDR", "").strip()
    if not addr or len(addr) > 253 or any(c.isspace() for c in addr):
        got = f"got {os.environ['MASTER_ADDR']!r}" if "MASTER_ADDR" in os.environ else "it is not set"
        raise NpsrError(f"WORLD_SIZE is {world}, so MASTER_ADDR must name the host of rank 0, but {got}: start the "
                        "processes with torchrun, or unset WORLD_SIZE for one process")
    port = _env_int("MASTER_PORT", 1, 65535)
    if port is None:
        raise NpsrError(f"WORLD_SIZE is {world}, so MASTER_PORT must be set (a port from 1 to 65535): start the "
                        "processes with torchrun, or unset WORLD_SIZE for one process")
    try:
        timeout, problem = _timeout(), ""
    except NpsrError as e:
        if os.environ.get("TORCHELASTIC_USE_AGENT_STORE") != "True":
            raise
        timeout, problem = JOIN_SECONDS, str(e)  # torchrun's store is there: meet, and let rank 0 alone say it
    return Launch(rank, world, 0 if local is None else local, addr, port, timeout, problem)


@dataclass
class _Group:
    store: object  # torch.distributed.TCPStore
    rank: int
    world: int
    tag: str       # prefix of this run's keys (torchrun's restarts share its store)
    barriers: int = 0


_GROUP: _Group | None = None


def joined() -> bool:
    """Whether this process has joined other processes (``rank_and_world`` under torchrun)."""
    return _GROUP is not None


def _wait_for_port(launch: Launch, deadline: float, agent: bool) -> None:
    """Until rank 0's store listens at MASTER_ADDR:MASTER_PORT, or the deadline: plain connects, so
    that torch's store logs no failed attempt."""
    last = ""
    while True:
        try:
            socket.create_connection((launch.addr, launch.port), timeout=min(1.0, max(0.05, deadline - time.monotonic()))).close()
            return
        except OSError as e:
            last = e.strerror or str(e)
        if time.monotonic() > deadline:
            host = "torchrun's store (TORCHELASTIC_USE_AGENT_STORE)" if agent else "process 0"
            raise NpsrError(f"rank {launch.rank} found no {host} at MASTER_ADDR:MASTER_PORT {launch.addr}:{launch.port} "
                            f"within {launch.timeout:g} s ({last}; {TIMEOUT_ENV}): start every process, e.g. with torchrun")
        time.sleep(min(0.1, POLL * 5))


def _in_thread(make, deadline: float):
    """``make()`` run in a daemon thread, waited for in short slices (a signal reaches this thread at
    once) until the deadline (then TimeoutError; the thread is left to itself)."""
    import threading
    box: dict = {}

    def run():
        try:
            box["value"] = make()
        except BaseException as e:  # handed to the waiting thread
            box["error"] = e
    t = threading.Thread(target=run, name="npsr-meet", daemon=True)
    t.start()
    while t.is_alive():
        t.join(min(0.1, max(0.01, deadline - time.monotonic())))
        if t.is_alive() and time.monotonic() > deadline:
            raise TimeoutError
    if "error" in box:
        raise box["error"]
    return box["value"]


def _join(launch: Launch) -> _Group:
    import torch
    import torch.distributed as dist
    cuda = torch.cuda.is_available()
    if cuda and launch.local_rank >= torch.cuda.device_count():
        count = torch.cuda.device_count()
        raise NpsrError(f"LOCAL_RANK {launch.local_rank} asks for GPU {launch.local_rank} but this machine has {count}: "
                        f"start at most {count} processes a machine (torchrun --nproc-per-node {count})")
    deadline = time.monotonic() + launch.timeout
    where = f"{launch.addr}:{launch.port}"
    try:  # a name that does not resolve holds torch's store in retries, and fills stderr with its log
        socket.getaddrinfo(launch.addr, launch.port, type=socket.SOCK_STREAM)
    except OSError as e:
        raise NpsrError(f"MASTER_ADDR {launch.addr!r} does not name a host ({e.strerror or e}): set it to rank 0's host, "
                        "as torchrun does") from None
    agent = os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == "True"  # torchrun's own store, its rank 0 a client too
    master = launch.rank == 0 and not agent
    if not master:
        _wait_for_port(launch, deadline, agent)
    try:  # in a thread: a port where something other than a store listens holds torch's client forever
        store = _in_thread(lambda: dist.TCPStore(launch.addr, launch.port, launch.world, master, wait_for_workers=False,
                                                 timeout=COLLECTIVE if master else timedelta(seconds=30)), deadline)
    except TimeoutError:
        raise NpsrError(f"rank {launch.rank} found no answer from process 0 at MASTER_ADDR:MASTER_PORT {where} within "
                        f"{launch.timeout:g} s ({TIMEOUT_ENV}): is another program using the port?") from None
    except RuntimeError as e:  # torch's DistNetworkError: the port is taken, the host is not this one
        raise NpsrError(f"rank {launch.rank} cannot meet the others at MASTER_ADDR:MASTER_PORT {where}: "
                        f"{str(e).splitlines()[0]}") from None
    group = _Group(store, launch.rank, launch.world, f"npsr/{os.environ.get('TORCHELASTIC_RUN_ID', '')}/"
                                                      f"{os.environ.get('TORCHELASTIC_RESTART_COUNT', '0')}")
    try:
        if int(store.add(f"{group.tag}/rank{launch.rank}", 1)) > 1:
            raise NpsrError(f"RANK {launch.rank} is taken by another process at {where}: give each process its own RANK "
                            "(torchrun does)")
        key = f"{group.tag}/joined"
        store.add(key, 1)
        while (count := int(store.add(key, 0))) < launch.world:
            if time.monotonic() > deadline:
                raise NpsrError(f"only {count} of the {launch.world} processes (WORLD_SIZE) met at {where} within "
                                f"{launch.timeout:g} s ({TIMEOUT_ENV}): start every process, e.g. with torchrun")
            time.sleep(POLL)
    except RuntimeError as e:
        raise NpsrError(f"rank {launch.rank} lost the meeting point {where}: {str(e).splitlines()[0]}") from None
    if cuda:
        torch.cuda.set_device(launch.local_rank)
    dist.init_process_group("nccl" if cuda else "gloo", store=dist.PrefixStore("default_pg", store),
                            rank=launch.rank, world_size=launch.world, timeout=COLLECTIVE)
    return group


def world_size() -> int:
    """The number of processes torchrun started (1 outside it), from its variables, checked; joins nothing."""
    if _GROUP is not None:
        return _GROUP.world
    env = launch()
    return 1 if env is None else env.world


def rank_and_world() -> tuple[int, int]:
    """(rank, world) under torchrun, joining the others on first use, else (0, 1). A process group
    that the caller has made itself is used as it is. Each rank's CUDA device is its ``LOCAL_RANK``."""
    global _GROUP
    if _GROUP is not None:
        return _GROUP.rank, _GROUP.world
    env = launch()
    if env is None:
        return 0, 1
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    _GROUP = _join(env)
    if env.problem:
        raise NpsrError(env.problem)
    return _GROUP.rank, _GROUP.world


class PeerExit(Exception):
    """Another rank ended early (``leave``): ``rank``, its exit ``code`` and the ``line`` it had to say."""

    def __init__(self, rank: int, code: int, line: str):
        super().__init__(line)
        self.rank, self.code, self.line = rank, code, line


def _exit_key(group: _Group, rank: int) -> str:
    return f"{group.tag}/exit{rank}"


def peer_exit() -> PeerExit | None:
    """The first other rank that has left (``leave``), or None (and None where the store is gone)."""
    g = _GROUP
    if g is None:
        return None
    try:
        for r in range(g.world):
            if r != g.rank and g.store.check([_exit_key(g, r)]):
                code, _, line = g.store.get(_exit_key(g, r)).decode().partition("\n")
                return PeerExit(r, int(code), line)
    except RuntimeError:
        return None
    return None


def _wait(group: _Group, done) -> None:
    """Poll ``done()`` until it holds; a rank that left first ends this one too (``PeerExit``)."""
    while not done():
        gone = peer_exit()
        if gone is not None:
            raise gone
        time.sleep(POLL)


def barrier() -> None:
    """Wait for every rank (nothing to wait for in one process)."""
    g = _GROUP
    if g is None:
        import torch.distributed as dist
        if dist.is_available() and dist.is_initialized():
            dist.barrier()
        return
    g.barriers += 1
    key = f"{g.tag}/barrier{g.barriers}"
    g.store.add(key, 1)
    _wait(g, lambda: int(g.store.add(key, 0)) >= g.world)


def share(value: object, source: int = 0) -> object:
    """``value`` as rank ``source`` has it, on every rank (pickled; a small object)."""
    g = _GROUP
    if g is None:
        import torch.distributed as dist
        if not (dist.is_available() and dist.is_initialized()):
            return value
        box = [value]
        dist.broadcast_object_list(box, src=source)
        return box[0]
    g.barriers += 1
    key = f"{g.tag}/share{g.barriers}"
    if g.rank == source:
        g.store.set(key, pickle.dumps(value))
        return value
    _wait(g, lambda: g.store.check([key]))
    return pickle.loads(g.store.get(key))


def leave(code: int, line: str, say, wait: bool = True) -> None:
    """End this rank's part with exit ``code`` and the one ``line`` that says why, told to the other
    ranks. ``say(line)`` prints it: on rank 0 (and in one process) always; on another rank only if
    rank 0 has not left within ``SETTLE_SECONDS`` (with ``wait``), since rank 0 says why."""
    g = _GROUP
    if g is None:
        say(line)
        return
    if g.rank == 0:
        say(line)
    try:
        g.store.set(_exit_key(g, g.rank), f"{code}\n{line}")
        if g.rank == 0 or not wait:
            return
        deadline = time.monotonic() + SETTLE_SECONDS
        while time.monotonic() < deadline:
            if g.store.check([_exit_key(g, 0)]):
                return
            time.sleep(POLL)
    except RuntimeError:  # the store went with rank 0
        pass
    if g.rank > 0 and wait:
        say(f"{line} (rank {g.rank})")
