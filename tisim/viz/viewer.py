"""Opening a recording: the native Rerun viewer, or the web viewer served locally (both ship in
the rerun-sdk wheel, run as ``python -m rerun``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from urllib.parse import quote

__all__ = ["check_recording", "viewer_command", "web_url"]

_MAGIC = b"RRF2"  # the first bytes of an .rrd file


def check_recording(path: str | Path) -> Path:
    """``path`` as a Path if it is a readable .rrd file; else a ValueError with a one-line message."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    if not path.is_file():
        raise ValueError(f"{path}: not a file (give the .rrd recording itself)")
    try:
        with path.open("rb") as handle:
            head = handle.read(len(_MAGIC))
    except OSError as error:
        raise ValueError(f"{path}: cannot be read ({error.strerror or error})") from None
    if head != _MAGIC:
        raise ValueError(f"{path}: not a Rerun recording (.rrd); write one with `tisim simulate ... --record FILE.rrd`")
    verify_recording(path)
    return path


#: seconds Rerun's verification may take (it reads the whole file: about 1 s for 100 MB here)
VERIFY_TIMEOUT_S = 600


def verify_recording(path: Path) -> None:
    """Rerun's own check (``rerun rrd verify``: every message decodes, the footer and its manifests are
    there) of ``path``; a truncated or damaged recording is a ValueError naming the file and the damage."""
    command = [sys.executable, "-m", "rerun", "rrd", "verify", str(path)]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=VERIFY_TIMEOUT_S, check=False)
    except subprocess.TimeoutExpired:
        raise ValueError(f"{path}: Rerun's verification did not finish in {VERIFY_TIMEOUT_S} s") from None
    except OSError as error:
        raise ValueError(f"cannot run Rerun's verification of {path}: {error}") from None
    output = (done.stdout + done.stderr).strip()
    if done.returncode == 0 and "1 file verified" in output:
        return
    lines = [line for line in output.splitlines() if line.strip() and not line.startswith("Error: Verification")]
    detail = lines[-1].replace(f'"{path.name}": ', "").replace(f'"{path}": ', "") if lines else "no data in it"
    if "0 files verified" in detail:
        detail = "it holds no complete message"
    raise ValueError(f"{path}: a damaged or truncated Rerun recording ({detail}); write it again (tisim simulate ..."
                     " --record FILE.rrd)")


def web_url(web_port: int, grpc_port: int) -> str:
    """The address that opens the served recording in a browser."""
    return f"http://127.0.0.1:{web_port}/?url={quote(f'rerun+http://127.0.0.1:{grpc_port}/proxy', safe='')}"


def viewer_command(path: Path, *, web: bool = False, web_port: int = 9090, grpc_port: int = 9876) -> list[str]:
    """The command line that shows ``path``: the native viewer, or (``web``) a local web viewer and
    the gRPC server it reads the recording from, both on 127.0.0.1."""
    command = [sys.executable, "-m", "rerun", str(path)]
    if web:
        command += ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port), "--port", str(grpc_port)]
    return command
