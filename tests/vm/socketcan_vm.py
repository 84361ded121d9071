#!/usr/bin/env python3
"""A small VM with a stock Debian kernel, for running the SocketCAN tests on a real vcan0.

    python tests/vm/socketcan_vm.py prepare [--refresh]    build (or check) the cached VM image
    python tests/vm/socketcan_vm.py run [--timeout S] -- CMD ARGS...
                                                           boot, run CMD inside, exit with its code

The machine this project is developed on has no SocketCAN in its kernel (AF_CAN unsupported). So
the VM boots Debian's own kernel under QEMU, loads the virtio, 9p, overlay and CAN modules from its
package, creates vcan0 (and brings up lo), mounts the host's root filesystem read-only over 9p
with a tmpfs overlay, chroots into it and runs one command with the host's python and virtual
environment. The command's output comes back on the second serial port (the kernel's console is
the first, kept in a log), followed by a marker line carrying its exit code; then the VM powers off.

Everything comes from the Debian archive through apt: qemu-system-x86 is apt-get installed when
missing; the kernel package and busybox-static are apt-get downloaded into the cache and unpacked
there (nothing goes into the host's /boot). The cache (default ~/.cache/cybership-autopilot/vm,
outside the clone so fresh clones share it; or $AUTOPILOT_VM_CACHE) holds a manifest with the sha256 of every .deb, the kernel image and the
initramfs; `prepare` on a warm cache checks them and downloads nothing.

No network device in the VM (-nic none, -nodefaults): only its loopback. Under TCG (software
emulation, the default: $AUTOPILOT_VM_ACCEL=kvm to try KVM) boot takes about 10 s.

Environment: AUTOPILOT_VM_CACHE (cache folder), AUTOPILOT_VM_KERNEL_PACKAGE (e.g.
linux-image-6.1.0-50-amd64; default: what linux-image-amd64 depends on, pinned in the manifest on
first prepare), AUTOPILOT_VM_ACCEL (tcg or kvm), AUTOPILOT_VM_MEMORY_MB, AUTOPILOT_VM_CPUS,
AUTOPILOT_VM_CPU_MODEL (QEMU -cpu; default max,fma=off under TCG), AUTOPILOT_VM_APPEND (extra
kernel command line, for debugging).
Standard library only: this file must run before the project's venv exists.
"""
from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import json
import lzma
import os
import platform
import re
import secrets
import shlex
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
FORMAT = 2  # bump when the cache layout or the image recipe changes
KERNEL_META = "linux-image-amd64"
BUSYBOX_PACKAGE = "busybox-static"
QEMU_PACKAGE = "qemu-system-x86"
QEMU = "qemu-system-x86_64"
# Modules the init needs; their dependencies come from each module's depends= (modinfo), as
# there is no modules.dep (no depmod run) in an unpacked package.
MODULE_TARGETS = ("virtio_pci", "virtio_rng", "9pnet_virtio", "9p", "overlay", "can_raw", "vcan")
MOUNT_TAG = "hostroot"
# Under TCG: every feature QEMU emulates (numpy needs x86-64-v2; glibc's AVX2 string functions are
# the fast ones here), but no FMA: glibc's libm then takes its plain SSE2 paths, which TCG runs
# about 8 times faster than the FMA ones (np.tanh: 0.2 s instead of 1.9 s for 600k values).
TCG_CPU = "max,fma=off"
DEFAULT_TIMEOUT_S = 600.0
# The guest's daemon and simulator run in real time on an emulated CPU some ten times slower than
# the host's, so a busy host core beside them stalls them: the GNSS circle took 26 s alone, 67 s
# beside one busy core, and did not end within 390 s in stop 25's CI. Where the host permits it
# (root), QEMU runs at a higher priority than what shares the host with it; at -10 a contended core
# gives its threads about nine parts in ten (CFS weights 9548 against 1024). The same circle then
# took 34 s beside the busy core.
QEMU_NICENESS = -10

# PID 1 of the VM (busybox sh). @MODULES@ is the load order; the run folder (on the host's
# filesystem, seen at the same path through the 9p mount) holds cmd.sh and the marker nonce.
INIT = r"""#!/bin/busybox sh
/bin/busybox --install -s /bin
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
out=/dev/ttyS1
say() { echo "vm-init: $*"; }
die() { say "FAILED: $*"; echo "VM-INIT-FAILED: $*" > $out; poweroff -f; sleep 60; }
for m in @MODULES@; do
    insmod /lib/modules/$m.ko || die "insmod $m"
done
ip link set lo up || die "lo up"
ip link add dev vcan0 type vcan || die "ip link add vcan0"
ip link set up vcan0 || die "vcan0 up"
mkdir -p /host /rw /root
mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize=512000,cache=loose @TAG@ /host || die "mount 9p"
mount -t tmpfs -o mode=0755 tmpfs /rw || die "tmpfs"
mkdir -p /rw/upper /rw/work
mount -t overlay -o lowerdir=/host,upperdir=/rw/upper,workdir=/rw/work overlay /root || die "overlay"
mount -t proc proc /root/proc || die "proc"
mount -t sysfs sysfs /root/sys || die "sysfs"
mount -t devtmpfs devtmpfs /root/dev || die "devtmpfs"
mkdir -p /root/dev/shm /root/dev/pts /root/run
mount -t tmpfs -o mode=1777 tmpfs /root/dev/shm
mount -t devpts devpts /root/dev/pts
# No tmpfs over /tmp: the overlay already makes it writable, and a checkout there (CI clones into
# temporary folders) must stay visible.
mount -t tmpfs -o mode=0755 tmpfs /root/run
run=""
for arg in $(cat /proc/cmdline); do
    case "$arg" in autopilot_run=*) run="${arg#autopilot_run=}";; esac
done
[ -n "$run" ] && [ -f "/root$run/cmd.sh" ] || die "no command (autopilot_run=$run)"
nonce=$(cat "/root$run/nonce")
read up rest < /proc/uptime
echo "VM-BOOTED-$nonce uptime=$up" > $out
chroot /root /bin/sh "$run/cmd.sh" < /dev/null > $out 2>&1
rc=$?
echo "VM-EXIT-CODE-$nonce=$rc" > $out
say "command exited with $rc; powering off"
poweroff -f
sleep 60
"""
KERNEL_CMDLINE = "console=ttyS0 quiet loglevel=4 panic=-1 rdinit=/init random.trust_cpu=on mitigations=off"


class VMUnavailable(RuntimeError):
    """No VM can be prepared or started here; the message says why."""


def log(message: str) -> None:
    print(f"[socketcan-vm] {message}", file=sys.stderr, flush=True)


def cache_dir() -> Path:
    # Outside the repository by default, so that every fresh clone (CI's) finds it warm.
    xdg = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return Path(os.environ.get("AUTOPILOT_VM_CACHE") or xdg / "cybership-autopilot" / "vm").resolve()


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def recipe_digest(kernel_package: str) -> str:
    recipe = json.dumps([FORMAT, INIT, MODULE_TARGETS, KERNEL_CMDLINE, kernel_package])
    return hashlib.sha256(recipe.encode()).hexdigest()


# ---------------------------------------------------------------- apt

def _apt(args: list[str], cwd: Path | None = None, capture: bool = True) -> subprocess.CompletedProcess:
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive", LC_ALL="C")
    return subprocess.run(args, cwd=cwd, env=env, text=True, stdin=subprocess.DEVNULL,
                          stdout=subprocess.PIPE if capture else None, stderr=subprocess.STDOUT if capture else None)


class Apt:
    """apt-get/apt-cache, with one `apt-get update` at most, and only when something is not found."""

    def __init__(self):
        self.updated = False
        self.downloads: list[str] = []
        if not shutil.which("apt-get"):
            raise VMUnavailable("no apt-get: the VM image is built from Debian packages")

    def update(self) -> None:
        if self.updated:
            return
        self._need_root("apt-get update")
        log("apt-get update")
        result = _apt(["apt-get", "update", "-q", "-o", "DPkg::Lock::Timeout=300"])
        if result.returncode != 0:
            raise VMUnavailable(f"apt-get update failed (no package archive?):\n{result.stdout[-2000:]}")
        self.updated = True

    @staticmethod
    def _need_root(what: str) -> None:
        if os.geteuid() != 0:
            raise VMUnavailable(f"{what} needs root")

    def candidate(self, package: str) -> str | None:
        for attempt in range(2):
            result = _apt(["apt-cache", "policy", package])
            match = re.search(r"Candidate:\s*(\S+)", result.stdout)
            if match and match.group(1) != "(none)":
                return match.group(1)
            if attempt == 0:
                self.update()
        return None

    def kernel_package(self) -> str:
        if not self.candidate(KERNEL_META):
            raise VMUnavailable(f"no {KERNEL_META} in the package archive")
        result = _apt(["apt-cache", "depends", KERNEL_META])
        names = re.findall(r"Depends:\s*(linux-image-\S+)", result.stdout)
        if not names:
            raise VMUnavailable(f"cannot tell which kernel {KERNEL_META} depends on:\n{result.stdout}")
        return names[0]

    def install(self, package: str) -> None:
        self._need_root(f"installing {package}")
        for attempt in range(2):
            log(f"apt-get install --no-install-recommends {package}")
            result = _apt(["apt-get", "install", "-y", "-q", "-o", "DPkg::Lock::Timeout=300", "--no-install-recommends",
                           package])
            if result.returncode == 0:
                return
            if attempt == 0 and not self.updated:
                self.update()
                continue
            raise VMUnavailable(f"apt-get install {package} failed:\n{result.stdout[-2000:]}")

    def download(self, package: str, into: Path) -> Path:
        """`apt-get download` one package into a folder; the path of the .deb."""
        version = self.candidate(package)
        if version is None:
            raise VMUnavailable(f"package {package} not in the archive")
        into.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=into) as tmp:
            os.chmod(tmp, 0o777)  # apt's _apt sandbox user writes here
            log(f"apt-get download {package}={version}")
            result = _apt(["apt-get", "download", "-q", f"{package}={version}"], cwd=Path(tmp))
            debs = list(Path(tmp).glob("*.deb"))
            if result.returncode != 0 or len(debs) != 1:
                raise VMUnavailable(f"apt-get download {package} failed:\n{result.stdout[-2000:]}")
            self.downloads.append(package)
            target = into / debs[0].name
            debs[0].replace(target)
        return target


# ---------------------------------------------------------------- kernel modules

def modinfo(data: bytes) -> dict[str, str]:
    """The key=value pairs of an ELF64 kernel module's .modinfo section."""
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        raise ValueError("not a little-endian ELF64 file")
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)

    def section(i):
        name, _type, _flags, _addr, offset, size = struct.unpack_from("<IIQQQQ", data, shoff + i * shentsize)
        return name, offset, size

    _, strtab_off, strtab_size = section(shstrndx)
    strtab = data[strtab_off:strtab_off + strtab_size]
    for i in range(shnum):
        name, offset, size = section(i)
        if strtab[name:strtab.index(b"\0", name)] == b".modinfo":
            info = {}
            for item in data[offset:offset + size].split(b"\0"):
                key, sep, value = item.decode("utf-8", "replace").partition("=")
                if sep:
                    info.setdefault(key, value)
            return info
    raise ValueError("no .modinfo section")


def _module_name(path: Path) -> str:
    name = path.name
    for suffix in (".xz", ".zst", ".gz"):
        name = name.removesuffix(suffix)
    return name.removesuffix(".ko").replace("-", "_")


def read_module(path: Path) -> bytes:
    """A module's ELF bytes: decompressed here, as busybox insmod may not do it."""
    if path.name.endswith(".xz"):
        return lzma.decompress(path.read_bytes())
    if path.name.endswith(".zst"):
        return subprocess.run(["zstd", "-dc", str(path)], check=True, stdout=subprocess.PIPE).stdout
    if path.name.endswith(".gz"):
        import gzip
        return gzip.decompress(path.read_bytes())
    return path.read_bytes()


def module_load_order(module_root: Path, targets=MODULE_TARGETS) -> list[tuple[str, Path]]:
    """(name, file) for the targets and everything they depend on, dependencies first."""
    files = {}
    for path in sorted(module_root.rglob("*.ko*")):
        files.setdefault(_module_name(path), path)
    builtin_file = module_root / "modules.builtin"
    builtin = {_module_name(Path(line.strip())) for line in builtin_file.read_text().splitlines() if line.strip()} \
        if builtin_file.exists() else set()
    order: list[tuple[str, Path]] = []
    state: dict[str, str] = {}

    def visit(name: str, chain: tuple[str, ...]):
        name = name.replace("-", "_")
        if state.get(name) == "done" or name in builtin and name not in files:
            return
        if state.get(name) == "visiting":
            raise VMUnavailable(f"module dependency cycle: {' -> '.join(chain + (name,))}")
        if name not in files:
            raise VMUnavailable(f"kernel module {name} (needed by {' -> '.join(chain) or 'the VM'}) is neither "
                                f"in the package nor built in")
        state[name] = "visiting"
        depends = modinfo(read_module(files[name])).get("depends", "")
        for dep in sorted(d for d in depends.split(",") if d):
            visit(dep, chain + (name,))
        state[name] = "done"
        order.append((name, files[name]))

    for target in targets:
        visit(target, ())
    return order


# ---------------------------------------------------------------- initramfs

def newc_archive(entries: list[tuple[str, int, bytes, tuple[int, int]]]) -> bytes:
    """A cpio archive in the kernel's "newc" format: (path, mode, data, (rdev major, minor))."""
    out = bytearray()

    def pad4():
        out.extend(b"\0" * (-len(out) % 4))

    for ino, (path, mode, data, (rmajor, rminor)) in enumerate([*entries, ("TRAILER!!!", 0, b"", (0, 0))], 1):
        name = path.encode() + b"\0"
        fields = (ino if path != "TRAILER!!!" else 0, mode, 0, 0, 2 if mode & 0o040000 else 1, 0, len(data),
                  0, 0, rmajor, rminor, len(name), 0)
        out.extend(b"070701" + b"".join(b"%08X" % v for v in fields))
        out.extend(name)
        pad4()
        out.extend(data)
        pad4()
    return bytes(out)


def build_initramfs(busybox: bytes, modules: list[tuple[str, bytes]], dest: Path) -> None:
    init = INIT.replace("@MODULES@", " ".join(name for name, _ in modules)).replace("@TAG@", MOUNT_TAG)
    directory, executable, regular = 0o040755, 0o100755, 0o100644
    entries = [(d, directory, b"", (0, 0)) for d in ("bin", "dev", "proc", "sys", "lib", "lib/modules", "mnt")]
    entries += [("dev/console", 0o020600, b"", (5, 1)),
                ("init", executable, init.encode(), (0, 0)),
                ("bin/busybox", executable, busybox, (0, 0))]
    entries += [(f"lib/modules/{name}.ko", regular, data, (0, 0)) for name, data in modules]
    tmp = dest.with_suffix(".tmp")
    tmp.write_bytes(newc_archive(entries))
    tmp.replace(dest)


# ---------------------------------------------------------------- prepare

@dataclass
class Image:
    root: Path
    manifest: dict

    @property
    def kernel(self) -> Path:
        return self.root / self.manifest["files"]["kernel"]["path"]

    @property
    def initramfs(self) -> Path:
        return self.root / self.manifest["files"]["initramfs"]["path"]


@contextlib.contextmanager
def _locked(root: Path):
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _read_manifest(root: Path) -> dict | None:
    try:
        return json.loads((root / "manifest.json").read_text())
    except (OSError, ValueError):
        return None


def _valid(root: Path, manifest: dict | None, kernel_package: str | None) -> bool:
    """Whether the cached image matches its manifest and the wanted kernel and recipe."""
    if not manifest or manifest.get("format") != FORMAT:
        return False
    if kernel_package and manifest.get("kernel_package") != kernel_package:
        return False
    if manifest.get("recipe") != recipe_digest(manifest.get("kernel_package", "")):
        return False
    for entry in manifest.get("files", {}).values():
        path = root / entry["path"]
        if not path.is_file() or sha256(path) != entry["sha256"]:
            return False
    return {"kernel_deb", "busybox_deb", "kernel", "initramfs"} <= set(manifest.get("files", {}))


def _cached_deb(root: Path, manifest: dict | None, key: str, package: str) -> Path | None:
    """A .deb already in the cache with the hash the manifest recorded for it."""
    entry = (manifest or {}).get("files", {}).get(key)
    if not entry or entry.get("package") != package:
        return None
    path = root / entry["path"]
    return path if path.is_file() and sha256(path) == entry["sha256"] else None


def ensure_qemu(apt: Apt | None = None) -> str:
    path = shutil.which(QEMU)
    if path:
        return path
    if platform.system() != "Linux" or platform.machine() not in ("x86_64", "AMD64"):
        raise VMUnavailable(f"{QEMU} missing and this is not an x86-64 Linux to install it on")
    (apt or Apt()).install(QEMU_PACKAGE)
    path = shutil.which(QEMU)
    if not path:
        raise VMUnavailable(f"{QEMU_PACKAGE} installed but {QEMU} not found")
    return path


def prepare(refresh: bool = False) -> Image:
    """The cached VM image, built from the Debian archive when missing or not matching its hashes."""
    if platform.system() != "Linux":
        raise VMUnavailable("the VM runner needs Linux")
    root = cache_dir()
    wanted = os.environ.get("AUTOPILOT_VM_KERNEL_PACKAGE") or None
    with _locked(root):
        manifest = _read_manifest(root)
        if not refresh and _valid(root, manifest, wanted):
            ensure_qemu()
            return Image(root, manifest)
        apt = Apt()
        ensure_qemu(apt)
        pinned = None if refresh else (manifest or {}).get("kernel_package")
        package = wanted or pinned or apt.kernel_package()
        t0 = time.monotonic()
        debs = root / "debs"
        kernel_deb = _cached_deb(root, manifest, "kernel_deb", package)
        if kernel_deb is None:
            try:
                kernel_deb = apt.download(package, debs)
            except VMUnavailable:
                if wanted or not pinned:
                    raise
                # The archive keeps only the current kernel ABI: the pinned one may be gone.
                log(f"{package} is no longer in the archive: taking the current {KERNEL_META}")
                package = apt.kernel_package()
                kernel_deb = apt.download(package, debs)
        busybox_deb = _cached_deb(root, manifest, "busybox_deb", BUSYBOX_PACKAGE) or apt.download(BUSYBOX_PACKAGE, debs)
        image = root / "image"
        with tempfile.TemporaryDirectory(dir=root) as tmp:
            unpacked = Path(tmp)
            log(f"unpacking {kernel_deb.name} and {busybox_deb.name}")
            for deb in (kernel_deb, busybox_deb):
                subprocess.run(["dpkg-deb", "-x", str(deb), str(unpacked)], check=True)
            kernels = sorted((unpacked / "boot").glob("vmlinuz-*"))
            if len(kernels) != 1:
                raise VMUnavailable(f"expected one vmlinuz in {kernel_deb.name}, found {kernels}")
            release = kernels[0].name.removeprefix("vmlinuz-")
            module_root = next(p for p in (unpacked / "lib/modules" / release, unpacked / "usr/lib/modules" / release)
                               if p.is_dir())
            order = module_load_order(module_root)
            log(f"kernel {release}; modules in load order: {' '.join(name for name, _ in order)}")
            busybox = next(p for p in (unpacked / "bin/busybox", unpacked / "usr/bin/busybox") if p.is_file())
            new = unpacked / "image"  # built aside, then swapped in: a VM starting meanwhile sees a whole image
            new.mkdir()
            shutil.copyfile(kernels[0], new / "vmlinuz")
            build_initramfs(busybox.read_bytes(), [(name, read_module(path)) for name, path in order],
                            new / "initramfs.cpio")
            if image.exists():
                image.rename(unpacked / "old-image")
            new.rename(image)
        files = {
            "kernel_deb": {"path": str(kernel_deb.relative_to(root)), "package": package},
            "busybox_deb": {"path": str(busybox_deb.relative_to(root)), "package": BUSYBOX_PACKAGE},
            "kernel": {"path": "image/vmlinuz"},
            "initramfs": {"path": "image/initramfs.cpio"},
        }
        for entry in files.values():
            entry["sha256"] = sha256(root / entry["path"])
        for stale in debs.glob("*.deb"):  # older kernels from before a --refresh
            if stale not in (kernel_deb, busybox_deb):
                stale.unlink()
        manifest = {"format": FORMAT, "kernel_package": package, "kernel_release": release,
                    "recipe": recipe_digest(package), "modules": [name for name, _ in order], "files": files,
                    "downloaded": apt.downloads, "prepared_in_s": round(time.monotonic() - t0, 1)}
        tmp_manifest = root / "manifest.json.tmp"
        tmp_manifest.write_text(json.dumps(manifest, indent=2) + "\n")
        tmp_manifest.replace(root / "manifest.json")
        downloaded = ", ".join(apt.downloads) or "nothing"
        log(f"image ready in {root} ({manifest['prepared_in_s']} s; downloaded: {downloaded})")
        return Image(root, manifest)


# ---------------------------------------------------------------- run

@dataclass
class RunResult:
    returncode: int | None     # the command's exit code; None when the VM never reported one
    output: str                # what the command printed (stdout and stderr), \r stripped
    boot_s: float | None       # host seconds from starting qemu to the command starting
    elapsed_s: float           # host seconds, qemu start to exit
    console: str = ""          # the kernel console (first serial port)
    error: str = ""            # why there is no exit code
    guest_uptime_at_start_s: float | None = None
    qemu_command: list[str] = field(default_factory=list)
    niceness: int | None = None  # QEMU's, as the host's scheduler saw it


def _accel() -> str:
    accel = os.environ.get("AUTOPILOT_VM_ACCEL", "tcg")
    if accel not in ("tcg", "kvm"):
        raise VMUnavailable(f"AUTOPILOT_VM_ACCEL must be tcg or kvm, got {accel!r}")
    return accel


def _priority_prefix() -> list[str]:
    """`nice -n QEMU_NICENESS` where the host permits a higher priority (root), else nothing."""
    nice = shutil.which("nice")
    return [nice, "-n", str(QEMU_NICENESS)] if nice and os.geteuid() == 0 else []


def write_command(run_dir: Path, argv: list[str], cwd: Path, env: dict[str, str]) -> None:
    lines = ["set -e"] + [f"export {k}={shlex.quote(v)}" for k, v in env.items()]
    lines += [f"cd {shlex.quote(str(cwd))}", "set +e", "exec " + " ".join(shlex.quote(a) for a in argv)]
    (run_dir / "cmd.sh").write_text("\n".join(lines) + "\n")


def guest_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = {"PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin", "HOME": "/root",
           "LANG": "C.UTF-8", "TERM": "dumb", "COLUMNS": "200", "TMPDIR": "/tmp", "PYTHONUNBUFFERED": "1",
           "AUTOPILOT_IN_VM": "1"}
    if os.environ.get("PYTHONPYCACHEPREFIX"):
        # The host's byte code (dev.py keeps it in .venv), read through the mount: under emulation
        # compiling the sources and rewriting the tests again would cost the guest tens of seconds.
        env["PYTHONPYCACHEPREFIX"] = os.environ["PYTHONPYCACHEPREFIX"]
    env.update(extra or {})
    return env


def run(argv: list[str], cwd: Path | str | None = None, env: dict[str, str] | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S, echo=None, image: Image | None = None) -> RunResult:
    """Boot the VM, run argv inside (cwd and paths as on the host), return its exit code and output.

    echo: called with each output line as it arrives (e.g. print), for progress.
    """
    image = image or prepare()
    qemu = ensure_qemu()
    runs = image.root / "runs"
    runs.mkdir(exist_ok=True)
    for old in sorted(runs.glob("run-*"), key=lambda p: p.stat().st_mtime)[:-5]:  # failed runs kept: the last 5
        shutil.rmtree(old, ignore_errors=True)
    run_dir = Path(tempfile.mkdtemp(prefix="run-", dir=runs))
    nonce = secrets.token_hex(8)
    (run_dir / "nonce").write_text(nonce + "\n")
    write_command(run_dir, list(argv), Path(cwd or os.getcwd()).resolve(), guest_env(env))
    if " " in str(run_dir):
        raise VMUnavailable(f"the cache path must not contain spaces: {run_dir}")
    console_path = run_dir / "console.log"
    accel = _accel()
    command = [
        qemu, "-nodefaults", "-no-user-config", "-machine", f"pc,accel={accel}",
        "-cpu", os.environ.get("AUTOPILOT_VM_CPU_MODEL") or (TCG_CPU if accel == "tcg" else "host"),
        "-smp", os.environ.get("AUTOPILOT_VM_CPUS", "2"),
        "-m", os.environ.get("AUTOPILOT_VM_MEMORY_MB", "2048"),
        "-display", "none", "-monitor", "none", "-no-reboot", "-nic", "none",
        "-kernel", str(image.kernel), "-initrd", str(image.initramfs),
        "-append", " ".join(filter(None, [KERNEL_CMDLINE, os.environ.get("AUTOPILOT_VM_APPEND"),
                                          f"autopilot_run={run_dir}"])),
        "-fsdev", "local,id=fsroot,path=/,security_model=none,readonly=on,multidevs=remap",
        "-device", f"virtio-9p-pci,fsdev=fsroot,mount_tag={MOUNT_TAG}",
        "-device", "virtio-rng-pci",
        "-serial", f"file:{console_path}",
        "-chardev", "stdio,id=out,signal=off", "-serial", "chardev:out",
    ]
    booted, done = f"VM-BOOTED-{nonce}", f"VM-EXIT-CODE-{nonce}="
    output: list[str] = []
    result = RunResult(None, "", None, 0.0, qemu_command=command)
    t0 = time.monotonic()
    process = subprocess.Popen(_priority_prefix() + command, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                               stderr=open(run_dir / "qemu.stderr", "w"))
    timer = threading.Timer(timeout_s, process.kill)
    timer.start()
    try:
        for raw in process.stdout:
            line = raw.decode("utf-8", "replace").rstrip("\r\n").replace("\r", "")
            if line.startswith(booted):
                result.boot_s = time.monotonic() - t0
                with contextlib.suppress(OSError):  # by now QEMU (nice exec()s it: the same pid)
                    result.niceness = os.getpriority(os.PRIO_PROCESS, process.pid)
                with contextlib.suppress(ValueError, IndexError):
                    result.guest_uptime_at_start_s = float(line.split("uptime=")[1])
                continue
            if line.startswith(done):
                with contextlib.suppress(ValueError):
                    result.returncode = int(line[len(done):])
                continue
            if line.startswith("VM-INIT-FAILED"):
                result.error = line
            output.append(line)
            if echo is not None:
                echo(line)
        process.wait()
    finally:
        timer.cancel()
        if process.poll() is None:
            process.kill()
            process.wait()
    result.elapsed_s = time.monotonic() - t0
    result.output = "\n".join(output)
    with contextlib.suppress(OSError):
        result.console = console_path.read_text(errors="replace")
    if result.returncode is None and not result.error:
        stderr = (run_dir / "qemu.stderr").read_text(errors="replace").strip()
        result.error = (f"the VM gave no exit code (qemu exit {process.returncode}"
                        f"{', killed after the %.0f s timeout' % timeout_s if result.elapsed_s >= timeout_s else ''})"
                        f"{': ' + stderr if stderr else ''}")
    if result.returncode is not None:
        shutil.rmtree(run_dir, ignore_errors=True)
    return result


# ---------------------------------------------------------------- command line

def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    p = commands.add_parser("prepare", help="build or check the cached VM image")
    p.add_argument("--refresh", action="store_true",
                   help="re-resolve the kernel package (what linux-image-amd64 depends on) and rebuild")
    r = commands.add_parser("run", help="boot the VM and run one command inside")
    r.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds before the VM is killed")
    r.add_argument("--cwd", type=Path, default=Path.cwd(), help="working directory inside (default: this one)")
    r.add_argument("--env", action="append", default=[], metavar="K=V", help="extra environment inside")
    r.add_argument("cmd", nargs=argparse.REMAINDER, help="-- CMD ARGS...")
    args = parser.parse_args(argv)
    try:
        if args.command == "prepare":
            t0 = time.monotonic()
            image = prepare(refresh=args.refresh)
            m = image.manifest
            print(f"{m['kernel_package']} ({m['kernel_release']}) in {image.root}: "
                  f"kernel {m['files']['kernel']['sha256'][:12]}, initramfs {m['files']['initramfs']['sha256'][:12]}; "
                  f"{time.monotonic() - t0:.1f} s")
            return 0
        cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
        if not cmd:
            parser.error("run needs a command: run -- CMD ARGS...")
        env = dict(item.split("=", 1) for item in args.env)
        result = run(cmd, cwd=args.cwd, env=env, timeout_s=args.timeout, echo=lambda line: print(line, flush=True))
    except VMUnavailable as exc:
        log(f"unavailable: {exc}")
        return 125
    log(f"boot {result.boot_s if result.boot_s is None else round(result.boot_s, 1)} s, "
        f"whole run {result.elapsed_s:.1f} s, exit code {result.returncode}")
    if result.returncode is None:
        log(result.error)
        log("kernel console (last lines):\n" + "\n".join(result.console.splitlines()[-30:]))
        return 125
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
