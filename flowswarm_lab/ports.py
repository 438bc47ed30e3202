"""Free ports on 127.0.0.1 for the live runs, the benchmarks and the tests: one implementation.

Each answer is a port that was free a moment ago (bound, read, released): the caller binds it
soon after. Blocks are chosen at a random base, so that two processes asking at once (two test
workers) rarely pick the same one; each port of a block is checked by binding it.
"""

from __future__ import annotations

import random
import socket


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """One port (TCP by default; ``socket.SOCK_DGRAM`` for UDP) that the kernel handed out."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    return free_port(socket.SOCK_STREAM)


def free_udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def free_port_block(
    n: int, kind: int = socket.SOCK_DGRAM, start: int = 20000, stop: int = 60000
) -> int:
    """A base port b with b .. b+n-1 all free on 127.0.0.1 (UDP by default), checked by binding."""
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(start, stop - n)
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, kind)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no block of {n} free ports found")


def free_udp_block(n: int) -> int:
    return free_port_block(n, socket.SOCK_DGRAM)
