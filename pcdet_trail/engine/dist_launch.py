"""`python -m pcdet_trail.engine.dist_launch SCRIPT NGPUS [args...]`: what scripts/dist_train.sh and
dist_test.sh run. Picks a random free port (as OpenPCDet's scripts do with $RANDOM and `nc`), prints the
torchrun command and replaces itself with it:

    python -m torch.distributed.run --nproc_per_node=NGPUS --rdzv_endpoint=localhost:PORT SCRIPT --launcher pytorch ARGS

Multi-node through env: NNODES, NODE_RANK, MASTER_ADDR, MASTER_PORT (then torchrun's --nnodes/--node_rank/
--master_addr/--master_port are used); extra torchrun options in TORCHRUN_ARGS.
"""
from __future__ import annotations

import os
import random
import shlex
import socket
import sys
from typing import List, Mapping, Optional, Sequence
from pcdet_trail.utils.errors import PcdetTrailError, UsageError


def port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def random_free_port(rng: Optional[random.Random] = None, tries: int = 200) -> int:
    """A port in [10000, 59151] that can be bound now (OpenPCDet's range: (R << 15 | R) % 49152 + 10000)."""
    rng = rng or random.SystemRandom()
    for _ in range(tries):
        port = rng.randrange(49152) + 10000
        if port_is_free(port):
            return port
    raise UsageError(f"no free TCP port found in {tries} tries; set MASTER_PORT")


def torchrun_command(script: str, nprocs: int, script_args: Sequence[str], env: Mapping[str, str]) -> List[str]:
    """The torchrun argv for `script` with `nprocs` processes on this node."""
    cmd = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nprocs}"]
    nnodes = int(env.get("NNODES", "1"))
    if nnodes > 1:
        for key in ("NODE_RANK", "MASTER_ADDR", "MASTER_PORT"):
            if key not in env:
                raise UsageError(f"multi-node (NNODES={nnodes}) needs {key} in the environment")
        cmd += [f"--nnodes={nnodes}", f"--node_rank={env['NODE_RANK']}", f"--master_addr={env['MASTER_ADDR']}",
                f"--master_port={env['MASTER_PORT']}"]
    else:
        port = int(env["MASTER_PORT"]) if env.get("MASTER_PORT") else random_free_port()
        cmd += [f"--rdzv_endpoint=localhost:{port}"]
    cmd += shlex.split(env.get("TORCHRUN_ARGS", ""))
    return cmd + [script, "--launcher", "pytorch", *script_args]


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) < 2:
        print("usage: python -m pcdet_trail.engine.dist_launch SCRIPT NGPUS [script args...]", file=sys.stderr)
        return 2
    script, nprocs = argv[0], argv[1]
    if not nprocs.isdigit() or int(nprocs) < 1:
        print(f"dist_launch: error: NGPUS must be a positive integer, got '{nprocs}'", file=sys.stderr)
        return 2
    try:
        cmd = torchrun_command(script, int(nprocs), argv[2:], os.environ)
    except PcdetTrailError as err:
        print(f"dist_launch: error: {err}", file=sys.stderr)
        return 2
    print("+ " + " ".join(shlex.quote(c) for c in cmd), flush=True)
    os.execv(cmd[0], cmd)
    return 0  # not reached: execv replaces the process


if __name__ == "__main__":
    sys.exit(main())
