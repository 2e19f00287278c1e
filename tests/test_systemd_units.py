"""The systemd unit, udev rules, sysusers/tmpfiles entries and the install targets (docs/systemd.md).

`systemd-analyze verify` runs on a copy of the unit whose ExecStart names an executable that
exists here (verify rejects a missing one, and /opt/seetree is not installed on a build
machine); everything else about the copy is the shipped file. Those tests skip, saying why,
only where systemd's tools are missing. The udev rules get a grammar check written here,
because `udevadm verify` needs systemd 254 or later (and runs too where it exists).
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from seetree_appliance.errors import ConfigError, DeviceError, SeeTreeError
from seetree_appliance.runtime.watchdog import WatchdogConfig

ROOT = Path(__file__).resolve().parents[1]
SYSTEMD = ROOT / "systemd"
UNIT = SYSTEMD / "seetree.service"
RULES = SYSTEMD / "99-seetree.rules"
SYSUSERS = SYSTEMD / "seetree.sysusers"
TMPFILES = SYSTEMD / "seetree.tmpfiles"
EXEC = "/opt/seetree/.venv/bin/seetree"


def parse_unit(text: str) -> dict[str, list[tuple[str, str]]]:
    """Sections -> [(key, value), ...] in order, repeated keys kept (systemd.syntax(7))."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    pending = ""
    for raw in text.splitlines():
        line = pending + raw.strip()
        pending = ""
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
            continue
        assert current is not None, f"key outside a section: {line!r}"
        key, sep, value = line.partition("=")
        assert sep, f"not a key=value line: {line!r}"
        current.append((key.strip(), value.strip()))
    return sections


UNIT_TEXT = UNIT.read_text()
SECTIONS = parse_unit(UNIT_TEXT)


def values(section: str, key: str) -> list[str]:
    return [v for k, v in SECTIONS.get(section, []) if k == key]


def one(section: str, key: str) -> str:
    found = values(section, key)
    assert len(found) == 1, f"[{section}] {key}= appears {len(found)} times: {found}"
    return found[0]


def words(section: str, key: str) -> list[str]:
    return [w for v in values(section, key) for w in v.split()]


def seconds(text: str) -> float:
    units = {"": 1, "s": 1, "sec": 1, "ms": 1e-3, "min": 60, "m": 60}
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*([a-z]*)", text)
    assert m and m.group(2) in units, text
    return float(m.group(1)) * units[m.group(2)]


# -- systemd-analyze ----------------------------------------------------------------------------
def analyze() -> str:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (Debian/Ubuntu: apt-get install systemd)")
    return tool


def verifiable_copy(tmp_path: Path, text: str = UNIT_TEXT) -> Path:
    """The unit with ExecStart's binary replaced by an executable stand-in under tmp_path."""
    fake = tmp_path / "bin" / "seetree"
    fake.parent.mkdir(parents=True, exist_ok=True)
    fake.write_text("#!/bin/sh\nexit 0\n")
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    assert text.count(f"ExecStart={EXEC} ") == 1
    copy = tmp_path / "seetree.service"
    copy.write_text(text.replace(f"ExecStart={EXEC} ", f"ExecStart={fake} "))
    return copy


def run_verify(unit: Path) -> subprocess.CompletedProcess:
    return subprocess.run([analyze(), "verify", "--man=no", str(unit)], capture_output=True, text=True,
                          timeout=120)


def test_systemd_analyze_verify_is_clean(tmp_path):
    proc = run_verify(verifiable_copy(tmp_path))
    ours = [line for line in (proc.stdout + proc.stderr).splitlines() if "seetree" in line]
    assert proc.returncode == 0 and not ours, proc.stdout + proc.stderr


def test_verify_would_catch_a_broken_unit(tmp_path):
    """verify exits 0 on unknown keys and bad values, so the test above reads its output: prove that works."""
    broken = UNIT_TEXT.replace("WatchdogSec=10", "WatchdogSecs=10").replace("Restart=always", "Restart=alwayz")
    out = run_verify(verifiable_copy(tmp_path, broken))
    text = out.stdout + out.stderr
    assert "Unknown key" in text and "WatchdogSecs" in text and "alwayz" in text, text


def test_systemd_analyze_security_exposure(tmp_path):
    tool = analyze()
    proc = subprocess.run([tool, "security", "--offline=yes", str(verifiable_copy(tmp_path))],
                          capture_output=True, text=True, timeout=120)
    if proc.returncode != 0 and "offline" in proc.stderr:
        pytest.skip(f"this systemd-analyze has no offline security check: {proc.stderr.strip()}")
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", proc.stdout + proc.stderr)
    assert m, proc.stdout + proc.stderr
    assert float(m.group(1)) <= 4.0, proc.stdout  # 3.6 with systemd 252; 10 is an unprotected service


# -- the unit's directives --------------------------------------------------------------------
def test_the_service_is_type_notify_with_a_watchdog():
    assert one("Service", "Type") == "notify"
    assert one("Service", "NotifyAccess") == "main"
    assert one("Service", "ExecStart") == f"{EXEC} run --config /etc/seetree/seetree.toml"
    watchdog_s = seconds(one("Service", "WatchdogSec"))
    assert watchdog_s == 10
    # a hung loop is noticed loop_stale_s after its last beat, pings come every WatchdogSec/2
    assert WatchdogConfig().loop_stale_s < watchdog_s / 2
    assert seconds(one("Service", "TimeoutStartSec")) >= 120  # first start builds the TensorRT engine


def test_restarts_never_stop_except_after_a_configuration_error():
    assert one("Service", "Restart") == "always"
    assert 1 <= seconds(one("Service", "RestartSec")) <= 10
    assert one("Unit", "StartLimitIntervalSec") == "0"  # no rate limit: never dead for good
    assert not values("Service", "StartLimitIntervalSec") and not values("Unit", "StartLimitBurst")
    prevent = words("Service", "RestartPreventExitStatus")
    assert prevent == [str(ConfigError.exit_code)]
    # a device that cannot be opened must be restarted, so its code must differ
    assert DeviceError.exit_code != ConfigError.exit_code and str(DeviceError.exit_code) not in prevent
    assert SeeTreeError.exit_code == ConfigError.exit_code == 2


def test_stop_settings():
    assert one("Service", "KillSignal") == "SIGTERM"
    assert 5 <= seconds(one("Service", "TimeoutStopSec")) <= 60
    assert one("Service", "LimitCORE") == "0"


def test_hardening():
    assert one("Service", "User") == "seetree"
    assert one("Service", "ProtectSystem") == "strict"
    assert set(words("Service", "ReadWritePaths")) == {"/var/lib/seetree", "/var/log/seetree"}
    assert one("Service", "StateDirectory") == "seetree" and one("Service", "LogsDirectory") == "seetree"
    for key in ("NoNewPrivileges", "PrivateTmp", "ProtectHome", "ProtectKernelModules", "ProtectControlGroups",
                "RestrictSUIDSGID", "LockPersonality"):
        assert one("Service", key) == "yes", key
    assert one("Service", "CapabilityBoundingSet") == ""
    assert not values("Service", "PrivateDevices")  # would hide the sensors
    assert not values("Service", "MemoryDenyWriteExecute")  # numba's LLVM JIT needs W+X pages
    assert "AF_NETLINK" in words("Service", "RestrictAddressFamilies")  # libusb hot-plug


def test_device_allow_list():
    assert one("Service", "DevicePolicy") == "closed"
    allowed = {}
    for v in values("Service", "DeviceAllow"):
        spec, rights = v.split()
        assert set(rights) <= set("rwm"), v
        allowed[spec] = rights
    for spec in ("char-usb_device", "char-ttyACM", "char-ttyTHS", "char-i2c", "char-video4linux",
                 "/dev/nvmap", "char-nvhost", "char-17000000.*"):
        assert allowed.get(spec) == "rw", (spec, allowed)
    # groups resolved at start: their drivers are loaded first
    for module in ("cdc_acm", "i2c_dev"):
        assert f"modprobe@{module}.service" in words("Unit", "Wants")
        assert f"modprobe@{module}.service" in words("Unit", "After")


def test_groups_agree_across_the_unit_rules_and_sysusers():
    rule_groups = set(re.findall(r'GROUP="([^"]+)"', RULES.read_text()))
    supplementary = set(words("Service", "SupplementaryGroups"))
    sysusers = [line.split() for line in SYSUSERS.read_text().splitlines() if line and not line.startswith("#")]
    members = {fields[2] for fields in sysusers if fields[0] == "m" and fields[1] == "seetree"}
    users = [fields[1] for fields in sysusers if fields[0] == "u"]
    assert users == [one("Service", "User")]
    assert rule_groups <= supplementary == members, (rule_groups, supplementary, members)
    assert {"dialout", "i2c", "video", "plugdev"} <= members


def test_tmpfiles_create_the_writable_paths():
    dirs = {}
    for line in TMPFILES.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            kind, path, mode, user, group, _age = line.split()
            assert kind == "d" and re.fullmatch(r"0[0-7]{3}", mode), line
            dirs[path] = (mode, user, group)
    for path in words("Service", "ReadWritePaths"):
        assert dirs[path][1:] == ("seetree", "seetree")
    assert "/var/cache/seetree/trt_cache" in dirs and dirs["/etc/seetree"][1] == "root"


def tool_or_skip(name: str) -> str:
    tool = shutil.which(name)
    if tool is None:
        pytest.skip(f"{name} is not installed (it comes with systemd)")
    return tool


def test_sysusers_creates_the_user_with_its_groups(tmp_path):
    tool = tool_or_skip("systemd-sysusers")
    (tmp_path / "etc").mkdir()
    proc = subprocess.run([tool, f"--root={tmp_path}", str(SYSUSERS)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    passwd = (tmp_path / "etc" / "passwd").read_text()
    assert re.search(r"^seetree:x:\d+:\d+:SeeTree appliance:/var/lib/seetree:\S*nologin$", passwd, re.M), passwd
    group = (tmp_path / "etc" / "group").read_text()
    for name in ("dialout", "i2c", "video", "plugdev"):
        assert re.search(rf"^{name}:x:\d+:(.*,)?seetree(,.*)?$", group, re.M), group


@pytest.mark.skipif(os.geteuid() != 0, reason="systemd-tmpfiles --root must chown to the seetree user: needs root")
def test_tmpfiles_apply(tmp_path):
    tool = tool_or_skip("systemd-tmpfiles")
    sysusers = tool_or_skip("systemd-sysusers")
    (tmp_path / "etc").mkdir()
    subprocess.run([sysusers, f"--root={tmp_path}", str(SYSUSERS)], check=True, capture_output=True, timeout=60)
    proc = subprocess.run([tool, f"--root={tmp_path}", "--create", str(TMPFILES)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    st = (tmp_path / "var/lib/seetree").stat()
    assert stat.S_IMODE(st.st_mode) == 0o750 and st.st_uid != 0
    assert (tmp_path / "var/cache/seetree/trt_cache").is_dir() and (tmp_path / "etc/seetree").is_dir()


def test_seetree_run_exits_with_the_code_that_stops_restarts(tmp_path):
    """A config that cannot be read is a ConfigError: the exit code RestartPreventExitStatus= names."""
    from seetree_appliance.cli import COMMAND_MODULES

    if "seetree_appliance.cli.run_cmd" not in COMMAND_MODULES:
        pytest.skip("`seetree run` is not registered yet")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "seetree_appliance", "run", "--config", str(tmp_path / "none.toml")],
                          capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert str(proc.returncode) in words("Service", "RestartPreventExitStatus"), proc.stderr
    assert "config file" in proc.stderr


# -- udev rules -------------------------------------------------------------------------------
MATCH_KEYS = {"ACTION", "DEVPATH", "KERNEL", "KERNELS", "NAME", "SYMLINK", "SUBSYSTEM", "SUBSYSTEMS", "DRIVER",
              "DRIVERS", "ATTR", "ATTRS", "SYSCTL", "TAG", "TAGS", "ENV", "CONST", "TEST", "PROGRAM", "RESULT"}
ASSIGN_KEYS = {"NAME", "SYMLINK", "OWNER", "GROUP", "MODE", "SECLABEL", "ATTR", "SYSCTL", "ENV", "TAG", "RUN",
               "LABEL", "GOTO", "IMPORT", "OPTIONS"}
NEEDS_ATTRIBUTE = {"ATTR", "ATTRS", "SYSCTL", "ENV", "CONST", "SECLABEL"}
TOKEN = re.compile(r'\s*([A-Z]+)(?:\{([^{}"]+)\})?\s*(==|!=|\+=|-=|:=|=)\s*"((?:[^"\\]|\\.)*)"\s*(?:,|$)')


def parse_rule(line: str) -> list[tuple[str, str | None, str, str]]:
    """A udev rule line as (key, attribute, operator, value) tokens, per udev(7); AssertionError if not."""
    tokens, pos = [], 0
    while pos < len(line):
        m = TOKEN.match(line, pos)
        assert m and m.end() > pos, f"cannot parse at column {pos}: {line[pos:]!r}"
        key, attr, op, value = m.groups()
        if op in ("==", "!="):
            assert key in MATCH_KEYS, f"{key} is not a match key"
        else:
            assert key in ASSIGN_KEYS, f"{key} cannot be assigned"
        if key in NEEDS_ATTRIBUTE:
            assert attr, f"{key} needs {{attribute}}"
        if key == "MODE" and op != "==":
            assert re.fullmatch(r"0[0-7]{3}", value), f"MODE {value!r} is not octal"
        tokens.append((key, attr, op, value))
        pos = m.end()
    assert any(op in ("==", "!=") for _k, _a, op, _v in tokens), f"no match in {line!r}"
    assert any(op not in ("==", "!=") for _k, _a, op, _v in tokens), f"no assignment in {line!r}"
    return tokens


RULE_LINES = [line for line in RULES.read_text().splitlines() if line.strip() and not line.lstrip().startswith("#")]


@pytest.mark.parametrize("line", RULE_LINES)
def test_udev_rule_syntax(line):
    parse_rule(line)


def test_the_parser_rejects_broken_rules():
    for bad in ('SUBSYSTEM="tty", MODE="0660"', 'SUBSYSTEM=="tty" GROUP="dialout"', 'ATTRS=="1546", MODE="0660"',
                'SUBSYSTEM=="tty", MODE="660"', 'SUBSYSTEM=="tty", GROUP==dialout', 'SUBSYSTEM=="tty", FOO="x"'):
        with pytest.raises(AssertionError):
            parse_rule(bad)


def rules_with(**match: str) -> list[dict[str, str]]:
    out = []
    for line in RULE_LINES:
        tokens = parse_rule(line)
        flat = {(f"{k}{{{a}}}" if a else k) + (op if op in ("==", "!=") else ""): v for k, a, op, v in tokens}
        if all(flat.get(k) == v for k, v in match.items()):
            out.append(flat)
    return out


def test_udev_gives_the_devices_their_names_and_groups():
    gnss = rules_with(**{"SUBSYSTEM==": "tty", "ATTRS{idVendor}==": "1546"})
    assert gnss and gnss[0]["SYMLINK"] == "seetree-gnss" and gnss[0]["GROUP"] == "dialout"
    assert gnss[0]["ENV{ID_MM_DEVICE_IGNORE}"] == "1"
    imu = rules_with(**{"KERNEL==": "ttyTHS0"})
    assert imu and imu[0]["SYMLINK"] == "seetree-imu"
    i2c = rules_with(**{"SUBSYSTEM==": "i2c-dev"})
    assert i2c and i2c[0]["GROUP"] == "i2c" and i2c[0]["MODE"] == "0660"
    for product in ("0b07", "0b3a"):  # D435, D435i
        cam = rules_with(**{"ATTR{idVendor}==": "8086", "ATTR{idProduct}==": product})
        assert cam and cam[0]["GROUP"] == "plugdev" and cam[0]["MODE"] == "0660", product
    assert 'MODE="0666"' not in RULES.read_text()  # nothing world-writable


def test_config_and_flash_use_the_udev_names():
    assert "/dev/seetree-gnss" in (ROOT / "seetree_appliance/data/configs/jetson.toml").read_text()
    assert "GNSS_PORT    ?= /dev/seetree-gnss" in (ROOT / "Makefile").read_text()


def test_udevadm_verify_where_available():
    tool = shutil.which("udevadm")
    if tool is None:
        pytest.skip("udevadm is not installed here; the grammar check above stands in for it")
    probe = subprocess.run([tool, "verify", "--help"], capture_output=True, text=True, timeout=30)
    if probe.returncode != 0:
        pytest.skip("this udevadm has no `verify` (systemd < 254)")
    proc = subprocess.run([tool, "verify", str(RULES)], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def udev_parse_messages(rules_dir: Path) -> list[str]:
    """What udev's own rule parser says about the files in `rules_dir`: `udevadm test` in a private
    mount namespace where rules_dir is bind-mounted over /etc/udev/rules.d (nothing outside changes)."""
    tool, unshare = shutil.which("udevadm"), shutil.which("unshare")
    if tool is None or unshare is None:
        pytest.skip("udevadm or unshare is not installed")
    if os.geteuid() != 0:
        pytest.skip("a private mount namespace for udevadm test needs root")
    script = f"mount --bind {rules_dir} /etc/udev/rules.d && {tool} test --action=add /sys/class/tty/tty0"
    proc = subprocess.run([unshare, "--mount", "--propagation", "private", "sh", "-c", script],
                          capture_output=True, text=True, timeout=120)
    text = proc.stdout + proc.stderr
    if "Reading rules file: /etc/udev/rules.d/" not in text:
        pytest.skip(f"udevadm test could not run here: {text.strip()[-300:]}")
    return [line for line in text.splitlines() if line.startswith("/etc/udev/rules.d/")]


def test_udev_parses_the_rules(tmp_path):
    """udev's parser (systemd's udevadm) on the shipped file: nothing but groups this machine lacks."""
    (tmp_path / RULES.name).write_text(RULES.read_text())
    (tmp_path / "98-broken.rules").write_text('SUBSYSTEM=="tty", FOO="x"\n')  # proves problems are reported
    messages = udev_parse_messages(tmp_path)
    assert any("98-broken.rules:1" in m and "FOO" in m for m in messages), messages
    ours = [m for m in messages if RULES.name in m]
    lacking = {g for g in ("dialout", "i2c", "video", "plugdev") if not _group_exists(g)}
    allowed = [m for m in ours if re.search(r"Unknown group '(\w+)', ignoring", m)
               and re.search(r"Unknown group '(\w+)'", m).group(1) in lacking]
    assert ours == allowed, ours


def _group_exists(name: str) -> bool:
    import grp

    try:
        grp.getgrnam(name)
        return True
    except KeyError:
        return False


# -- Makefile targets -------------------------------------------------------------------------
def make(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    tool = shutil.which("make")
    if tool is None:
        pytest.skip("make is not installed")
    proc = subprocess.run([tool, "--no-print-directory", "-C", str(ROOT), *args], capture_output=True,
                          text=True, timeout=120)
    if check:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def test_make_install_expands_into_destdir(tmp_path):
    out = make("-n", "install", f"DESTDIR={tmp_path}").stdout
    for target in ("/etc/systemd/system/seetree.service", "/etc/udev/rules.d/99-seetree.rules",
                   "/usr/lib/sysusers.d/seetree.conf", "/usr/lib/tmpfiles.d/seetree.conf",
                   "/opt/seetree/.venv/bin/python -m pip install"):
        assert f"{tmp_path}{target}" in out, (target, out)
    assert f'if [ -z "{tmp_path}" ]' in out  # the live-system steps are guarded by DESTDIR


def test_make_install_stages_files_without_touching_the_system(tmp_path):
    """The real recipe with the venv steps stubbed out (PYTHON/PY_INSTALL=true): files land under DESTDIR."""
    dest = tmp_path / "root"
    args = ("install", f"DESTDIR={dest}", "PYTHON=true", "PY_INSTALL=true")
    make(*args)
    assert (dest / "etc/systemd/system/seetree.service").read_text() == UNIT_TEXT
    assert (dest / "etc/udev/rules.d/99-seetree.rules").read_text() == RULES.read_text()
    assert (dest / "usr/lib/sysusers.d/seetree.conf").read_text() == SYSUSERS.read_text()
    assert (dest / "opt/seetree/docs/systemd.md").is_file()
    assert os.readlink(dest / "opt/seetree/models/trt_cache") == "/var/cache/seetree/trt_cache"
    config = dest / "etc/seetree/seetree.toml"
    assert config.read_text() == (ROOT / "seetree_appliance/data/configs/jetson.toml").read_text()
    config.write_text("# the site's own\n")
    make(*args)  # again: an existing config is kept
    assert config.read_text() == "# the site's own\n"


def test_make_deploy_needs_a_host():
    proc = make("-n", "deploy", check=False)
    assert proc.returncode != 0 and "HOST=" in proc.stderr
    out = make("-n", "deploy", "HOST=seetree@jetson.local").stdout
    assert "rsync" in out and "seetree@jetson.local:seetree-src/" in out
    assert "sudo make install" in out and "systemctl restart seetree.service" in out


def test_make_run_and_flash_commands():
    assert ".venv/bin/seetree run --config /etc/seetree/seetree.toml" in make("-n", "run").stdout
    assert "seetree run --config /tmp/x.toml" in make("-n", "run", "CONFIG=/tmp/x.toml").stdout
    out = make("-n", "flash", "GNSS_PORT=/dev/ttyACM3").stdout
    assert "seetree flash gnss --port /dev/ttyACM3" in out and "systemctl is-active" in out
    phony = " ".join(re.findall(r"^\.PHONY:(.*)$", (ROOT / "Makefile").read_text(), re.M)).split()
    assert {"run", "install", "deploy", "flash"} <= set(phony)
