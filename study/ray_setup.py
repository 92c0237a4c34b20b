"""Starting Ray for a study, or joining a cluster, safely and quietly.

``init_ray(None, num_cpus)`` starts the study's own local Ray; ``init_ray("HOST:PORT", None)`` (or
``RAY_ADDRESS``) joins a running cluster. Both leave ``ray.init`` quiet: no dashboard, Ray's own log lines
at WARNING and above only, worker output not forwarded. Failures raise ``PreflightError`` with one line.

Local Ray: token authentication stays on. Ray 2.60 turns it on by default for a cluster that
``ray.init()`` starts, and its servers listen on every interface of the machine, not on loopback (the
GCS and the raylet bind ``*:PORT``, checked with ``ss -ltn``; ``_node_ip_address="127.0.0.1"`` is turned
into the machine's address by ``ray._private.services.resolve_ip_for_localhost``), so without the token
anyone who reaches the machine's network could run code in the study's Ray. Only Ray's notice "Token
authentication is enabled for this Ray cluster ..." is dropped, by a filter on the logger that prints
it. When no token exists yet, one is written to ``~/.ray/auth_token`` readable by its owner only (Ray
would write it with the umask's mode, usually readable by every local user). ``RAY_AUTH_MODE=disabled``
in the environment still turns authentication off, as in Ray. The local Ray is always a new one
(``address="local"``): with no address, ``ray.init`` would join the last cluster that ``ray start``
started on this machine.

Cluster: before ``ray.init``, a short probe in a subprocess asks the cluster's GCS for its id without a
token, then, if that is refused, with the token Ray would use (``RAY_AUTH_TOKEN``, else the file named
by ``RAY_AUTH_TOKEN_PATH``, else ``~/.ray/auth_token``, the file ``ray get-auth-token --generate``
writes). The driver then runs in the cluster's mode: ``RAY_AUTH_MODE`` is set to ``token`` or
``disabled`` in this process. The two must agree (a token-mode driver on a cluster without
authentication loses its actors), and Ray itself enables the token for an explicit address only when
``RAY_AUTH_MODE=token`` is set (``ray._private.worker.init`` looks for a token by itself only for no
address or ``auto``), which is why a documented cluster run failed after 20 retries. A
missing or wrong token, an unreachable address or a mode set by hand that contradicts the cluster
fails in seconds with one line.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import socket
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from study.preflight import PreflightError

AUTH_MODE_ENV = "RAY_AUTH_MODE"
"""Ray's switch: ``token`` or ``disabled`` (unset: Ray's default, token for a local ``ray.init``)."""
TOKEN_ENV = "RAY_AUTH_TOKEN"
"""The token itself (Ray's first source)."""
TOKEN_PATH_ENV = "RAY_AUTH_TOKEN_PATH"
"""A file holding the token (Ray's second source; Ray aborts when it is set but unreadable or empty)."""
DEFAULT_TOKEN_FILE = Path(".ray") / "auth_token"
"""Ray's default token file, under the home folder (third source; written by ``ray get-auth-token --generate``)."""
GCS_DEFAULT_PORT = 6379
"""The port ``ray start --head`` uses unless told otherwise."""
PROBE_TIMEOUT_S = 10.0
"""Default bound for the cluster probe (connecting, then asking the GCS, in a subprocess)."""
TOKEN_NOTICE_LOGGER = "ray._private.authentication.authentication_token_setup"
"""The logger that prints Ray's token notice on every local start."""
TOKEN_NOTICE = "Token authentication is enabled for this Ray cluster"
"""The start of that notice; only records starting with it are dropped."""
LEAN_ENV = "STUDY_RAY_LEAN"
"""Set to ``1`` (the test suite does): a local Ray starts without its autoscaler monitor, its log monitor
and its minimal dashboard API server, and its raylet prestarts no idle workers (see ``_lean_local_start``)."""
PRESTART_FLAG = "--num_prestart_python_workers="
"""The raylet's command-line flag for the idle workers it starts ahead of any task."""
PRESTART_NONE = PRESTART_FLAG + "0"
"""That flag as the lean start gives it."""
TOKEN_HELP = ("`ray get-auth-token` on the head node prints the cluster's token; put it in ~/.ray/auth_token "
              "here (mode 600), or set RAY_AUTH_TOKEN, or RAY_AUTH_TOKEN_PATH to a file holding it")
"""How to get the token, the end of every token error."""


class _DropTokenNotice(logging.Filter):
    """Drops Ray's "Token authentication is enabled ..." notice, nothing else of its logger."""

    def __init__(self) -> None:
        super().__init__()
        self.dropped = 0
        """Notices dropped so far in this process."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.getMessage().startswith(TOKEN_NOTICE):
            self.dropped += 1
            return False
        return True


def quiet_token_notice() -> int:
    """Install the notice filter on Ray's authentication logger (once per process); returns how many
    notices it has dropped so far."""
    logger = logging.getLogger(TOKEN_NOTICE_LOGGER)
    for existing in logger.filters:
        if isinstance(existing, _DropTokenNotice):
            return existing.dropped
    logger.addFilter(_DropTokenNotice())
    return 0


# ------------------------------------------------------------------------------------------- tokens
@dataclass(frozen=True)
class TokenSource:
    """Where the token Ray would use comes from."""

    where: str
    """Human-readable source, e.g. ``RAY_AUTH_TOKEN_PATH=/x/token`` or ``~/.ray/auth_token``."""
    path: Path | None
    """The token file, None when the token is in ``RAY_AUTH_TOKEN``."""


def default_token_path() -> Path:
    """``~/.ray/auth_token`` of this user (HOME decides, as in Ray)."""
    return Path.home() / DEFAULT_TOKEN_FILE


def find_token() -> TokenSource | None:
    """The token source Ray would use, in Ray's order, or None when there is no token.

    Raises PreflightError when ``RAY_AUTH_TOKEN_PATH`` names a file that cannot be read or is empty
    (Ray aborts the process in that case instead of falling back).
    """
    if os.environ.get(TOKEN_ENV, "").strip():
        return TokenSource(TOKEN_ENV, None)
    named = os.environ.get(TOKEN_PATH_ENV)
    if named:
        path = Path(named).expanduser()
        try:
            text = path.read_text().strip()
        except OSError as exc:
            raise PreflightError(f"{TOKEN_PATH_ENV}={named} cannot be read ({exc.strerror or exc}); "
                                 f"{TOKEN_HELP}") from None
        if not text:
            raise PreflightError(f"{TOKEN_PATH_ENV}={named} is empty; {TOKEN_HELP}")
        return TokenSource(f"{TOKEN_PATH_ENV}={named}", path)
    path = default_token_path()
    try:
        if path.read_text().strip():
            return TokenSource(str(path), path)
    except OSError:
        pass
    return None


def ensure_local_token() -> Path | None:
    """Write a new token to ``~/.ray/auth_token`` (mode 600) when Ray would need one and none exists.

    Ray's local start would create the same kind of token (``secrets.token_hex(32)``) with the umask's
    mode. The file appears complete or not at all (written aside, then hard-linked into place), so two
    studies starting at once share one token. Returns the new file, or None when nothing was written.
    """
    if os.environ.get(AUTH_MODE_ENV, "token").lower() != "token" or find_token() is not None:
        return None
    path = default_token_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, scratch = tempfile.mkstemp(prefix=".auth_token-", dir=path.parent)  # mkstemp: mode 600
    try:
        os.write(fd, secrets.token_hex(32).encode())
        os.close(fd)
        try:
            os.link(scratch, path)
        except FileExistsError:
            return None  # another process wrote it first; Ray uses that one
    finally:
        os.unlink(scratch)
    return path


# -------------------------------------------------------------------------------------------- probe
def parse_address(address: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``[v6]:PORT``) -> (host, port); PreflightError for anything else."""
    host, sep, port = address.strip().rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise PreflightError(f"Ray address {address!r} is not HOST:PORT; use the address `ray start --head` "
                             f"prints, e.g. 10.0.0.5:{GCS_DEFAULT_PORT}")
    return host, int(port)


def check_reachable(address: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """A TCP connection to the cluster's GCS port opens within ``timeout_s``; else PreflightError.

    A closed port fails at once and a black-holed address after ``timeout_s``, where the GCS client's
    own retries would take 20 s or more.
    """
    host, port = parse_address(address)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return
    except ConnectionRefusedError:
        reason = "connection refused"
    except socket.timeout:
        reason = f"no answer within {timeout_s:g} s (a wrong host, or a firewall dropping the traffic?)"
    except OSError as exc:
        reason = exc.strerror or str(exc)
    raise PreflightError(f"cannot reach a Ray cluster at {address}: {reason}; is `ray start --head "
                         f"--port={port}` running on {host}?")


@dataclass(frozen=True)
class ClusterProbe:
    """What the cluster's GCS answered, without and with the token."""

    plain: str
    """``ok``, ``unauthenticated`` or ``error: ...`` for a request without a token."""
    with_token: str | None
    """The same for a request with this machine's token; None when not tried (plain ok, or no token)."""


# Runs in a fresh interpreter: the GCS client of Ray's C++ core retries, logs each failure to stderr
# and reads the authentication mode into a process-wide config; a subprocess keeps all of that out of
# the driver and can be bounded by a timeout. InnerGcsClient.standalone is Ray's internal client (as
# used by ray._private.node); its timeout is not a hard bound, hence the subprocess timeout as well.
_PROBE_CODE = """
import json, os, sys
address, timeout_ms = sys.argv[1], int(sys.argv[2])
from ray._raylet import AuthenticationTokenLoader, Config, InnerGcsClient
from ray.exceptions import AuthenticationError

def probe(mode):
    os.environ["RAY_AUTH_MODE"] = mode
    Config.initialize("")
    AuthenticationTokenLoader.instance().reset_cache()
    try:
        InnerGcsClient.standalone(address, None, timeout_ms)
        return "ok"
    except AuthenticationError:
        return "unauthenticated"
    except Exception as exc:
        return "error: " + (str(exc).strip().splitlines() or [type(exc).__name__])[0]

plain = probe("disabled")
with_token = probe("token") if plain == "unauthenticated" and sys.argv[3] == "1" else None
print(json.dumps({"plain": plain, "with_token": with_token}))
"""


def probe_cluster(address: str, try_token: bool, timeout_s: float = PROBE_TIMEOUT_S) -> ClusterProbe:
    """Ask the GCS at ``address`` for the cluster id without a token and, if refused and ``try_token``,
    with the token Ray finds here. Raises PreflightError when no Ray GCS answers within ``timeout_s``."""
    env = {k: v for k, v in os.environ.items() if k not in (AUTH_MODE_ENV, "RAY_ADDRESS")}
    command = [sys.executable, "-c", _PROBE_CODE, address, str(int(timeout_s * 1000)), "1" if try_token else "0"]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s + 5.0, env=env)
    except subprocess.TimeoutExpired:
        raise PreflightError(f"{address} accepts connections but no Ray cluster answered within {timeout_s:g} s; "
                             f"is it the address `ray start --head` printed?") from None
    try:
        answer = json.loads(done.stdout.strip().splitlines()[-1])
        return ClusterProbe(answer["plain"], answer["with_token"])
    except (IndexError, ValueError, KeyError):
        detail = (done.stderr.strip().splitlines() or ["no output"])[-1][:300]
        raise PreflightError(f"probing the Ray cluster at {address} failed (exit {done.returncode}): {detail}") from None


def cluster_auth_mode(address: str, timeout_s: float = PROBE_TIMEOUT_S) -> str:
    """The authentication mode the driver needs for the cluster at ``address``: ``token`` or ``disabled``.

    Checks the address first (``check_reachable``), then probes the GCS. An explicit ``RAY_AUTH_MODE``
    must match the cluster. Raises PreflightError, with how to get the token where that is the problem.
    """
    check_reachable(address, timeout_s)
    explicit = os.environ.get(AUTH_MODE_ENV)
    token = find_token() if explicit is None or explicit.lower() == "token" else None
    probe = probe_cluster(address, try_token=token is not None, timeout_s=timeout_s)
    if probe.plain.startswith("error"):
        raise PreflightError(f"no Ray cluster answered at {address}: {probe.plain[len('error: '):][:300]}")
    if probe.plain == "ok":
        if explicit is not None and explicit.lower() == "token":
            raise PreflightError(f"the Ray cluster at {address} runs without token authentication, but "
                                 f"{AUTH_MODE_ENV}=token is set here; the driver and the cluster need the same "
                                 f"mode: unset {AUTH_MODE_ENV}")
        return "disabled"
    if explicit is not None and explicit.lower() != "token":
        raise PreflightError(f"the Ray cluster at {address} requires token authentication, but "
                             f"{AUTH_MODE_ENV}={explicit} is set here: unset it; {TOKEN_HELP}")
    if token is None:
        raise PreflightError(f"the Ray cluster at {address} requires token authentication and no token was "
                             f"found here; {TOKEN_HELP}")
    if probe.with_token == "ok":
        return "token"
    if probe.with_token == "unauthenticated":
        raise PreflightError(f"the Ray cluster at {address} rejected the token from {token.where}: it is "
                             f"not that cluster's token; {TOKEN_HELP}")
    raise PreflightError(f"no Ray cluster answered at {address} with the token: {probe.with_token}")


def _use_auth_mode(mode: str) -> None:
    """Run this process's Ray in ``mode``: the environment variable, and Ray's cached config re-read
    from it (``ray.init`` does the same when it enables token authentication for a local cluster)."""
    from ray._raylet import AuthenticationTokenLoader, Config

    os.environ[AUTH_MODE_ENV] = mode
    Config.initialize("")
    AuthenticationTokenLoader.instance().reset_cache()


# --------------------------------------------------------------------------------------------- init
@contextlib.contextmanager
def _lean_local_start():
    """While ``STUDY_RAY_LEAN=1``: the local Ray that ``ray.init`` starts inside leaves out three Python
    processes a study on one machine does not use: the autoscaler monitor (a local Ray has a fixed size),
    the log monitor (it only forwards worker output to the driver, which ``log_to_driver=False`` turns
    off) and the minimal dashboard API server (job submission and the state API; Tune uses neither).
    Each costs about 0.7 to 1.1 CPU-seconds at every start (measured with Ray 2.60 on the 2-core
    machine). Its raylet also prestarts no idle workers: it would start one per CPU, 0.55 CPU-s each to
    import Ray, and a Tune trial's actor takes a new process anyway (the smoke study ended with both
    prestarted workers idle; the suite's 26 local starts left 45 idle, 27 CPU-s). The test suite, with
    dozens of short local studies, pays all of these dozens of times; starting fewer processes at once
    also makes a start on a loaded machine less likely to time out.
    Ray's ``ray.init`` has no option for them, so the switch goes through Ray's internal ``RayParams``,
    ``Node`` and ``services.start_ray_process`` (the raylet's command line), patched for the one call and
    restored after; when their names change in a later Ray, the start is Ray's usual one. Off by
    default: a user's study starts Ray as Ray does."""
    if os.environ.get(LEAN_ENV) != "1":
        yield
        return
    try:
        from ray._private import node as ray_node
        from ray._private import parameter as ray_parameter

        original_params, original_api = ray_parameter.RayParams.__init__, ray_node.Node.start_api_server
    except (ImportError, AttributeError):
        yield
        return

    def params(self, *args, **kwargs):
        original_params(self, *args, **kwargs)
        self.include_log_monitor, self.no_monitor = False, True

    def api_server(self, *args, **kwargs):
        return None

    try:
        from ray._private import services as ray_services

        original_start = ray_services.start_ray_process
    except (ImportError, AttributeError):
        original_start = None

    def start(command, *args, **kwargs):
        command = [PRESTART_NONE if c.startswith(PRESTART_FLAG) else c for c in command]
        return original_start(command, *args, **kwargs)

    ray_parameter.RayParams.__init__, ray_node.Node.start_api_server = params, api_server
    if original_start is not None:
        ray_services.start_ray_process = start
    try:
        yield
    finally:
        ray_parameter.RayParams.__init__, ray_node.Node.start_api_server = original_params, original_api
        if original_start is not None:
            ray_services.start_ray_process = original_start


def init_ray(address: str | None, num_cpus: int | None, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """Start the study's local Ray (``address`` None and no ``RAY_ADDRESS``, or ``"local"``) with
    ``num_cpus`` CPUs (None: all cores), or join the cluster at ``address`` / ``RAY_ADDRESS``.

    Local: a new Ray, token authentication on (a token in ``~/.ray/auth_token``, mode 600, created if
    there is none), Ray's token notice silenced; ``RAY_AUTH_MODE=disabled`` turns authentication off.
    Cluster (``HOST:PORT``): the driver takes the cluster's authentication mode, found by a probe of a
    few seconds (see the module docstring); ``ray://`` (Ray Client) and ``auto`` addresses go to
    ``ray.init`` unprobed, and a ``RAY_AUTH_MODE`` other than ``token`` or ``disabled`` is left to Ray
    (only the address is checked). ``num_cpus`` with a cluster is an error: its nodes set their CPUs.

    Raises PreflightError (one line) for a bad ``num_cpus``, an unreachable cluster, or a missing or
    wrong token.
    """
    import ray

    quiet_token_notice()
    address = address or os.environ.get("RAY_ADDRESS") or None
    quiet = {"logging_level": "WARNING", "log_to_driver": False}
    if address is None or address == "local":
        if num_cpus is not None and (isinstance(num_cpus, bool) or not isinstance(num_cpus, int) or num_cpus < 1):
            raise PreflightError(f"--num-cpus must be an integer >= 1, got {num_cpus!r}")
        ensure_local_token()
        with _lean_local_start():
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, **quiet)
        return
    if num_cpus is not None:
        raise PreflightError(f"--num-cpus {num_cpus} sets the size of a local Ray; the cluster at {address} "
                             f"has the CPUs its nodes' `ray start --num-cpus` gave it: drop --num-cpus")
    explicit = os.environ.get(AUTH_MODE_ENV, "token").lower()
    if address != "auto" and not address.startswith("ray://"):
        if explicit in ("token", "disabled"):
            _use_auth_mode(cluster_auth_mode(address, timeout_s))
        else:  # another mode of Ray's (e.g. Kubernetes tokens): Ray's own, only the address is checked
            check_reachable(address, timeout_s)
    ray.init(address=address, **quiet)
