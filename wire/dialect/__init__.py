"""The lbdsil MAVLink dialect: common.xml plus sensor beacons and LBD charging status.

`lbdsil.xml` is the source. `load()` generates the Python module with pymavlink's mavgen on first
use and caches it per pymavlink version and XML digest (under $LBDSIL_CACHE_DIR, default
~/.cache/lbdsil), so the generated code always matches the installed pymavlink. Ground stations
that want the custom messages (MAVProxy `--dialect`, QGroundControl) use `lbdsil.xml` itself.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import os
import py_compile
import shutil
import sys
import tempfile
from pathlib import Path
from types import ModuleType

import pymavlink
from pymavlink.generator import mavgen, mavparse

XML = Path(__file__).resolve().parent / "lbdsil.xml"
INCLUDES = ("common.xml", "standard.xml", "minimal.xml")
MODULE_NAME = "lbdsil_mavlink_dialect"
_loaded: ModuleType | None = None


def cache_dir() -> Path:
    return Path(os.environ.get("LBDSIL_CACHE_DIR", Path.home() / ".cache" / "lbdsil"))


def _key() -> str:
    version = getattr(pymavlink, "__version__", "unknown")
    return hashlib.sha256(XML.read_bytes() + version.encode()).hexdigest()[:16]


def generate(out_py: Path) -> Path:
    """Run mavgen on lbdsil.xml (with pymavlink's own common.xml) and write the module to out_py."""
    defs = Path(pymavlink.__file__).parent / "dialects" / "v20"
    with tempfile.TemporaryDirectory() as tmp:
        for name in INCLUDES:
            shutil.copy(defs / name, Path(tmp) / name)
        xml = Path(tmp) / XML.name
        shutil.copy(XML, xml)
        opts = mavgen.Opts(str(Path(tmp) / "lbdsil"), wire_protocol=mavparse.PROTOCOL_2_0, language="Python3", validate=True)
        log = io.StringIO()
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            ok = mavgen.mavgen(opts, [str(xml)])
        if not ok:
            raise RuntimeError(f"mavgen failed on {XML}:\n{log.getvalue()}")
        out_py.parent.mkdir(parents=True, exist_ok=True)
        tmp_out = out_py.with_suffix(f".{os.getpid()}.tmp")
        shutil.copy(Path(tmp) / "lbdsil.py", tmp_out)
        tmp_out.replace(out_py)  # atomic: concurrent processes never see half a module
    return out_py


def load() -> ModuleType:
    """The generated dialect module (pymavlink MAVLink class, message classes, enums)."""
    global _loaded
    if _loaded is None:
        path = cache_dir() / f"lbdsil_dialect_{_key()}.py"
        if not path.exists():
            generate(path)
        cached = Path(importlib.util.cache_from_source(str(path)))
        if not cached.exists():
            # the 1.8 MB module costs ~50 MB more to import from source each start (no bytecode
            # cache, e.g. PYTHONDONTWRITEBYTECODE): compile it once, explicitly
            with contextlib.suppress(OSError, py_compile.PyCompileError):
                py_compile.compile(str(path), cfile=str(cached), doraise=True)
        spec = importlib.util.spec_from_file_location(MODULE_NAME, path)
        if spec is None or spec.loader is None:
            raise ImportError(f"cannot load the generated dialect {path}")
        module = importlib.util.module_from_spec(spec)
        sys.modules[MODULE_NAME] = module
        spec.loader.exec_module(module)
        _loaded = module
    return _loaded


def own_message_ids(m: ModuleType) -> frozenset[int]:
    """The ids of the messages `lbdsil.xml` adds (LBDSIL_*): unknown to ground stations and autopilots."""
    return frozenset(msgid for msgid, cls in m.mavlink_map.items() if cls.msgname.startswith("LBDSIL_"))
