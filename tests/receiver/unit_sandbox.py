"""The systemd unit's sandbox without systemd: its system-call filter, resolved the way systemd
resolves it, loaded with libseccomp, around a command (the receiver).  Used by test_sandbox.py.

    python tests/receiver/unit_sandbox.py allowed            the syscalls the unit allows, one a line
    python tests/receiver/unit_sandbox.py run -- CMD ...     CMD under the unit's filter

What it reproduces of ``systemd/occ-rx.service``: ``SystemCallFilter=`` (allow list, then the
deny lists and any later allow lists in order, groups resolved by ``systemd-analyze
syscall-filter``), ``SystemCallErrorNumber=EPERM`` (a denied call fails with EPERM, as under
systemd), ``SystemCallArchitectures=native``, ``RestrictAddressFamilies=`` (socket() for other
families fails with EAFNOSUPPORT), ``NoNewPrivileges=yes`` and the unit's ``Environment=``.
The file-system and device restrictions are not reproduced (they need mount namespaces).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import shlex
import socket
import subprocess
import sys
from pathlib import Path

UNIT = Path(__file__).resolve().parents[2] / "systemd" / "occ-rx.service"
SCMP_ACT_ALLOW = 0x7FFF0000
SCMP_CMP_EQ = 4


def SCMP_ACT_ERRNO(e: int) -> int:
    return 0x00050000 | (e & 0xFFFF)


def unit_properties(path: Path = UNIT) -> dict[str, list[str]]:
    props: dict[str, list[str]] = {}
    section = None
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line
            continue
        if section == "[Service]" and "=" in line:
            k, v = line.split("=", 1)
            props.setdefault(k.strip(), []).append(v.strip())
    return props


def syscall_groups() -> dict[str, list[str]]:
    """Every ``@group`` systemd knows, with its members (which may name other groups)."""
    out = subprocess.run(["systemd-analyze", "syscall-filter", "--no-pager"], capture_output=True, text=True,
                         check=True).stdout
    groups: dict[str, list[str]] = {}
    current = None
    for line in out.splitlines():
        if line.startswith("@"):
            current = line.split()[0]
            groups[current] = []
        elif current and line.strip() and not line.strip().startswith("#"):
            groups[current].append(line.strip().split()[0])
    return groups


def expand(items, groups) -> set[str]:
    names: set[str] = set()
    for it in items:
        if it.startswith("@"):
            if it not in groups:
                raise ValueError(f"systemd-analyze does not know the group {it}")
            names |= expand(groups[it], groups)
        else:
            names.add(it)
    return names


def allowed_syscalls(props: dict[str, list[str]] | None = None, groups=None) -> set[str]:
    props = unit_properties() if props is None else props
    groups = syscall_groups() if groups is None else groups
    allow: set[str] | None = None
    for line in props.get("SystemCallFilter", []):
        deny = line.startswith("~")
        items = expand(line.lstrip("~").split(), groups)
        if allow is None:
            if deny:
                raise ValueError("a deny-list-first SystemCallFilter is not reproduced here")
            allow = set(items)
        elif deny:
            allow -= items
        else:
            allow |= items
    if allow is None:
        raise ValueError(f"{UNIT} sets no SystemCallFilter")
    return allow


def _lib():
    name = ctypes.util.find_library("seccomp") or "libseccomp.so.2"
    lib = ctypes.CDLL(name, use_errno=True)
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = [ctypes.c_uint32]
    lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint,
                                           ctypes.c_void_p]
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    lib.seccomp_load.argtypes = [ctypes.c_void_p]
    return lib


class _Cmp(ctypes.Structure):
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int), ("datum_a", ctypes.c_uint64),
                ("datum_b", ctypes.c_uint64)]


FAMILIES = {"AF_UNIX": socket.AF_UNIX, "AF_INET": socket.AF_INET, "AF_INET6": socket.AF_INET6,
            "AF_NETLINK": 16, "AF_PACKET": 17}


def load_filter(allowed: set[str], families: list[str]) -> None:
    """Two filters, as systemd installs them: socket() families (RestrictAddressFamilies=), loaded first
    while seccomp() itself is still allowed, then the system-call allow list (default: EPERM)."""
    lib = _lib()
    if families:
        keep = {FAMILIES[f] for f in families}
        fam_ctx = lib.seccomp_init(SCMP_ACT_ALLOW)
        nr = lib.seccomp_syscall_resolve_name(b"socket")
        for fam in range(0, 64):
            if fam in keep:
                continue
            cmp = _Cmp(0, SCMP_CMP_EQ, fam, 0)
            if lib.seccomp_rule_add_array(ctypes.c_void_p(fam_ctx), SCMP_ACT_ERRNO(errno.EAFNOSUPPORT), nr, 1,
                                          ctypes.byref(cmp)) != 0:
                raise OSError("seccomp_rule_add(socket) failed")
        if lib.seccomp_load(ctypes.c_void_p(fam_ctx)) != 0:
            raise OSError("seccomp_load (address families) failed")
    ctx = lib.seccomp_init(SCMP_ACT_ERRNO(errno.EPERM))
    if not ctx:
        raise OSError("seccomp_init failed")
    for name in sorted(allowed):
        nr = lib.seccomp_syscall_resolve_name(name.encode())
        if nr < 0:
            continue  # not a system call of this architecture (systemd skips these too)
        if lib.seccomp_rule_add_array(ctypes.c_void_p(ctx), SCMP_ACT_ALLOW, nr, 0, None) != 0:
            raise OSError(f"seccomp_rule_add({name}) failed")
    if lib.seccomp_load(ctypes.c_void_p(ctx)) != 0:
        raise OSError("seccomp_load (system calls) failed")


def filter_refused() -> str | None:
    """Why this process cannot load a seccomp filter, or None when it can.  qemu-user refuses
    (prctl(PR_SET_SECCOMP) answers EINVAL: a guest's filter, in the guest's system-call numbers,
    cannot be applied to the emulator itself), and so may a kernel built without seccomp.  Tried
    in a child process, as loading a filter cannot be undone."""
    r = subprocess.run([sys.executable, __file__, "probe"], capture_output=True, text=True, timeout=120)
    try:
        rc, err = (int(x) for x in r.stdout.split())
    except ValueError:
        return f"the probe failed: {r.stderr.strip()[-300:]}"
    if rc == 0:
        return None
    return f"seccomp_load of an allow-all filter returned {rc} ({os.strerror(err) if err else 'no errno'})"


def unit_environment(props: dict[str, list[str]]) -> dict[str, str]:
    env = {}
    for line in props.get("Environment", []):
        for item in shlex.split(line):
            k, _, v = item.partition("=")
            env[k] = v
    return env


def run(cmd: list[str]) -> None:
    props = unit_properties()
    allowed = allowed_syscalls(props)
    os.environ.update(unit_environment(props))
    families = " ".join(props.get("RestrictAddressFamilies", [])).split()
    load_filter(allowed, families)  # libseccomp sets NO_NEW_PRIVS first (NoNewPrivileges=yes)
    os.execvp(cmd[0], cmd)


def main(argv: list[str]) -> int:
    if argv[:1] == ["allowed"]:
        print("\n".join(sorted(allowed_syscalls())))
        return 0
    if argv[:1] == ["probe"]:  # filter_refused's child: load an allow-all filter, print libseccomp's answer
        lib = _lib()
        rc = lib.seccomp_load(ctypes.c_void_p(lib.seccomp_init(SCMP_ACT_ALLOW)))
        print(rc, ctypes.get_errno())
        return 0
    if argv[:1] == ["run"]:
        cmd = argv[1:]
        if cmd[:1] == ["--"]:
            cmd = cmd[1:]
        run(cmd)
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
