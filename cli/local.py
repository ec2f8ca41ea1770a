"""`curiosity serve` as a process on this machine, on loopback ports: what the demo runs, and what
the tests and benchmarks start to talk to over the wire."""

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_s3_server() -> tuple[subprocess.Popen, str]:
    """moto's S3-compatible server as a process on a free loopback port, once it answers: (process,
    url). FileNotFoundError when moto_server is neither on PATH nor beside this Python."""
    import shutil

    exe = shutil.which("moto_server") or str(Path(sys.executable).parent / "moto_server")
    if not Path(exe).exists():
        raise FileNotFoundError("moto_server is not installed (pip install 'moto[server]')")
    port = free_port()
    proc = subprocess.Popen(
        [exe, "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            httpx.get(url, timeout=1)
            break
        except httpx.HTTPError:
            time.sleep(0.1)
    return proc, url


@dataclass
class LocalService:
    """A `curiosity serve` child process with the settings in `env` (CURIOSITY_ variables), its
    output in `data_dir/<log_name>`."""

    data_dir: Path
    env: dict = field(default_factory=dict)
    port: int = field(default_factory=free_port)
    grpc_port: int = field(default_factory=free_port)
    admin_key: str | None = None  # CURIOSITY_ADMIN_KEY, when set
    log_name: str = ""  # default serve-<port>.log
    proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    @property
    def log_path(self) -> Path:
        return self.data_dir / (self.log_name or f"serve-{self.port}.log")

    def command(self) -> list[str]:
        """The process to start: `curiosity serve` on this folder and these ports."""
        return [
            sys.executable,
            "-m",
            "curiosity.cli",
            "serve",
            "--data-dir",
            str(self.data_dir),
            "--port",
            str(self.port),
            "--grpc-port",
            str(self.grpc_port),
        ]

    def start(self, timeout: float = 180, ready: str = "/healthz") -> "LocalService":
        """Start it and wait until `ready` answers 200 and /healthz names this process (not another
        server that holds the port); RuntimeError (with the log's end) if it exits first,
        TimeoutError if it does not answer in time."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        env = {
            **os.environ,
            **({"CURIOSITY_ADMIN_KEY": self.admin_key} if self.admin_key else {}),
            **self.env,
        }
        self.log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            self.command(), env=env, stdout=self.log, stderr=subprocess.STDOUT
        )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"the service exited ({self.proc.returncode}): "
                    f"{self.log_path.read_text()[-3000:]}"
                )
            try:
                ours = (
                    httpx.get(self.url + "/healthz", timeout=2).json().get("pid") == self.proc.pid
                )
                if ours and (
                    ready == "/healthz" or httpx.get(self.url + ready, timeout=2).status_code == 200
                ):
                    return self
            except (
                httpx.HTTPError,
                ValueError,
                AttributeError,
            ):  # not up yet, or not a curiosity service
                pass
            time.sleep(0.1)
        self.stop()  # not left running behind the error
        raise TimeoutError(
            f"the service did not answer {ready} in {timeout} s; see {self.log_path}"
        )

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait()

    def stop(self, grace: float = 10) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(grace)
            except subprocess.TimeoutExpired:
                self.kill()
        if self.proc is not None:
            self.log.close()

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=60)
