"""The appliance's configuration: TOML -> frozen dataclasses with units; unknown keys rejected.

One section per dataclass, one key per field. Every key has a default (here, and only here),
a unit in its name or its doc, and a range or a list of allowed values that `load_config`
checks. Errors are `ConfigError`s naming the file, the section and the key.

Frames (see docs/calibration.md): the vehicle frame has its origin on the ground below the
odometry reference point (rear-axle centre of a tractor, wheelbase centre of a skid-steer),
x forward, y left, z up. Yaw angles are counter-clockwise seen from above; headings in the
map frame are counter-clockwise from grid east.

Later issues add sections: write a frozen dataclass whose fields use `_key(...)`, add it to
`AppConfig` and to `SECTIONS`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

from seetree_appliance import tomlschema
from seetree_appliance.errors import ConfigError
from seetree_appliance.outputs.nmea_server import NmeaSettings
from seetree_appliance.display.settings import DisplaySettings
from seetree_appliance.display.tuning import WidthPipelineConfig
from seetree_appliance.mapping.settings import MappingSettings
from seetree_appliance.outputs.status_http import HttpSettings
from seetree_appliance.runtime.checkpoint import CheckpointSettings
from seetree_appliance.runtime.gnss_health import GnssHealthSettings
from seetree_appliance.runtime.logs import LoggingSettings
from seetree_appliance.runtime.recorder import RecordingSettings
from seetree_appliance.runtime.startup import StartupSettings
from seetree_appliance.runtime.watchdog import WatchdogConfig
from seetree_appliance.tomlschema import KeySpec, format_value

# A config key: its default, unit, inclusive range or allowed values, and a one-line doc.
_key = tomlschema.key


@dataclass(frozen=True)
class VehicleConfig:
    """[vehicle] The vehicle carrying the appliance."""

    name: str = _key("vehicle", doc="a name for logs and recordings")
    max_speed_mps: float = _key(3.0, unit="m/s", lo=0.1, hi=15.0,
                                doc="fastest expected ground speed; faster odometry is rejected")


@dataclass(frozen=True)
class CameraConfig:
    """[camera] The RealSense D435 and its pose on the vehicle (docs/calibration.md, 'Camera')."""

    source: str = _key("realsense", choices=("realsense", "sim"), doc="real camera or simulated")
    serial: str = _key("", doc="camera serial number; empty = the first D435 found")
    width_px: int = _key(640, unit="px", choices=(424, 480, 640, 848, 1280), doc="stream width")
    height_px: int = _key(480, unit="px", choices=(240, 270, 360, 480, 720), doc="stream height")
    fps: int = _key(15, unit="1/s", choices=(6, 15, 30, 60), doc="frame rate")
    lever_arm_x_m: float = _key(0.80, unit="m", lo=-5.0, hi=5.0,
                                doc="depth origin (left imager) ahead of the vehicle origin")
    lever_arm_y_m: float = _key(-0.55, unit="m", lo=-5.0, hi=5.0,
                                doc="depth origin left of the vehicle origin (right is negative)")
    lever_arm_z_m: float = _key(0.45, unit="m", lo=0.0, hi=3.0,
                                doc="depth origin above the ground")
    yaw_deg: float = _key(-90.0, unit="deg", lo=-180.0, hi=180.0,
                          doc="optical axis from vehicle x, CCW from above (-90 = facing right)")
    pitch_deg: float = _key(0.0, unit="deg", lo=-60.0, hi=30.0,
                            doc="optical axis above the horizontal (negative looks down)")
    roll_deg: float = _key(0.0, unit="deg", lo=-30.0, hi=30.0,
                           doc="rotation about the optical axis, clockwise as the camera sees")
    max_depth_m: float = _key(2.0, unit="m", lo=0.3, hi=10.0,
                              doc="depth cut-off: only the adjacent row is nearer than this")


@dataclass(frozen=True)
class GnssConfig:
    """[gnss] The u-blox ZED-F9P receiver and its antenna (docs/calibration.md, 'GNSS antenna')."""

    source: str = _key("serial", choices=("serial", "sim", "none"), doc="NMEA serial port, simulated, or off")
    device: str = _key("/dev/ttyACM0", doc="serial device (USB CDC-ACM); a udev link is better")
    baud: int = _key(115200, unit="bit/s", choices=(9600, 38400, 115200, 230400, 460800, 921600),
                     doc="UART speed (ignored over USB)")
    rate_hz: float = _key(5.0, unit="Hz", lo=0.5, hi=20.0, doc="navigation rate to expect")
    antenna_x_m: float = _key(0.0, unit="m", lo=-5.0, hi=5.0,
                              doc="antenna phase centre ahead of the vehicle origin")
    antenna_y_m: float = _key(0.0, unit="m", lo=-5.0, hi=5.0,
                              doc="antenna phase centre left of the vehicle origin")
    antenna_z_m: float = _key(1.4, unit="m", lo=0.0, hi=6.0,
                              doc="antenna phase centre above the ground")


@dataclass(frozen=True)
class ImuConfig:
    """[imu] The BNO085 orientation sensor (docs/calibration.md, 'IMU yaw offset')."""

    source: str = _key("bno085", choices=("bno085", "sim", "none"), doc="real IMU, simulated, or off")
    interface: str = _key("i2c", choices=("i2c", "uart"), doc="how the BNO085 is wired (hardware/WIRING.md)")
    i2c_bus: int = _key(7, lo=0, hi=31, doc="I2C bus number: /dev/i2c-7 is header pins 3/5 on the Orin NX")
    i2c_address: int = _key(0x4A, choices=(0x4A, 0x4B), doc="0x4A (default) or 0x4B (address jumper)")
    uart_device: str = _key("/dev/ttyTHS0", doc="UART on header pins 8/10 (interface = uart)")
    report: str = _key("rotation_vector", choices=("rotation_vector", "game_rotation_vector"),
                       doc="rotation_vector is magnetometer-referenced; the game vector has no north")
    rate_hz: float = _key(100.0, unit="Hz", lo=1.0, hi=400.0, doc="report rate (the filter wants 100 Hz or more)")
    yaw_offset_deg: float = _key(0.0, unit="deg", lo=-180.0, hi=180.0,
                                 doc="added last: map heading = yaw - declination + convergence + this")
    magnetic_declination_deg: float = _key(0.0, unit="deg", lo=-90.0, hi=90.0,
                                           doc="magnetic north east of true north (positive east)")

    def heading_in_map_deg(self, yaw_deg, grid_convergence_deg: float = 0.0):
        """The vehicle's map-frame heading (deg, CCW from grid east) from a BNO085 yaw.

        `yaw_deg` is the driver's yaw: CCW from above, 0 = magnetic east. Magnetic -> true:
        subtract the declination; true -> map grid: add `grid_convergence_deg`, the map-frame
        heading of true north minus 90 deg; then add the mounting offset. The result is not
        wrapped. This is the one definition the calibration helper inverts.
        """
        return yaw_deg - self.magnetic_declination_deg + grid_convergence_deg + self.yaw_offset_deg


@dataclass(frozen=True)
class PowerConfig:
    """[power] Battery monitoring and the low-voltage shutdown (docs/hardware.md, 'Power')."""

    monitor: str = _key("ina260", choices=("ina260", "none"), doc="battery voltage/current sensor")
    i2c_bus: int = _key(7, lo=0, hi=31, doc="I2C bus of the INA260 (shared with the BNO085)")
    i2c_address: int = _key(0x40, lo=0x40, hi=0x4F, doc="INA260 address (A0/A1 jumpers)")
    low_voltage_warn_v: float = _key(12.4, unit="V", lo=9.0, hi=15.0,
                                     doc="battery voltage under which the display warns")
    low_voltage_shutdown_v: float = _key(12.0, unit="V", lo=9.0, hi=15.0,
                                         doc="battery voltage under which the appliance shuts down")
    low_voltage_hold_s: float = _key(30.0, unit="s", lo=1.0, hi=600.0,
                                     doc="how long the voltage must stay low before acting")


@dataclass(frozen=True)
class MapConfig:
    """[map] The orchard map the appliance localizes in (docs/map-format.md)."""

    path: str = _key("/etc/seetree/orchard.geojson", doc="orchard map: GeoJSON, the original's JSON, or CSV")


@dataclass(frozen=True)
class LocalizationConfig:
    """[localization] The particle filter's odometry source (where it starts: [startup])."""

    odometry: str = _key("wheel_imu", choices=("wheel", "wheel_imu", "gnss", "visual"),
                         doc="odometry source for the motion model (docs/localization.md)")


@dataclass(frozen=True)
class PerceptionConfig:
    """[perception] The trunk segmenter and the width pipeline (docs/perception.md)."""

    model: str = _key("/opt/seetree/models/trunks.onnx", doc="ONNX segmentation model")
    providers: str = _key("tensorrt,cuda,cpu", doc="onnxruntime provider preference, comma-separated")
    visual_odometry: str = _key("none", choices=("none", "orb", "sift"),
                                doc="run visual odometry on the frames (needed for odometry = visual)")


@dataclass(frozen=True)
class WheelConfig:
    """[wheel] Wheel odometry from the vehicle ($SEEWO lines, docs/sensors-wheel.md)."""

    source: str = _key("udp", choices=("udp", "serial", "sim", "none"), doc="input transport, simulated, or off")
    url: str = _key("udp://0.0.0.0:5606", doc="udp://HOST:PORT or serial:///dev/DEVICE?baud=N")


@dataclass(frozen=True)
class SimulationConfig:
    """[simulation] The simulated drive behind every `source = "sim"` device (docs/simulator.md)."""

    seed: int = _key(0, lo=0, hi=2**31 - 1, doc="seed of the simulated world and drive")
    drive: str = _key("demo", choices=("demo", "traversal", "serpentine"),
                      doc="demo: the end of a row, a headland turn and the next row; traversal: one whole row; "
                          "serpentine: whole rows one after another with headland turns (the soak)")
    row_lead_m: float = _key(40.0, unit="m", lo=1.0, hi=500.0, doc="demo drive: metres of row before the turn")
    next_row_m: float = _key(25.0, unit="m", lo=1.0, hi=500.0, doc="demo drive: metres into the next row")
    serpentine_rows: int = _key(5, lo=2, hi=100, doc="serpentine drive: how many whole rows")
    start_s: float = _key(0.0, unit="s", lo=0.0, hi=86400.0,
                          doc="start the drive this far in (a restarted appliance on a vehicle that carries "
                              "on from where it was)")


@dataclass(frozen=True)
class AppConfig:
    """The whole configuration, one attribute per section."""

    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    power: PowerConfig = field(default_factory=PowerConfig)
    map: MapConfig = field(default_factory=MapConfig)
    localization: LocalizationConfig = field(default_factory=LocalizationConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    wheel: WheelConfig = field(default_factory=WheelConfig)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    recording: RecordingSettings = field(default_factory=RecordingSettings)
    logging: LoggingSettings = field(default_factory=LoggingSettings)
    startup: StartupSettings = field(default_factory=StartupSettings)
    checkpoint: CheckpointSettings = field(default_factory=CheckpointSettings)
    gnss_health: GnssHealthSettings = field(default_factory=GnssHealthSettings)
    nmea_output: NmeaSettings = field(default_factory=NmeaSettings)
    http_output: HttpSettings = field(default_factory=HttpSettings)
    display: DisplaySettings = field(default_factory=DisplaySettings)
    width_pipeline: WidthPipelineConfig = field(default_factory=WidthPipelineConfig)
    mapping: MappingSettings = field(default_factory=MappingSettings)


SECTIONS: dict[str, type] = {
    "vehicle": VehicleConfig,
    "camera": CameraConfig,
    "gnss": GnssConfig,
    "imu": ImuConfig,
    "power": PowerConfig,
    "map": MapConfig,
    "localization": LocalizationConfig,
    "perception": PerceptionConfig,
    "wheel": WheelConfig,
    "simulation": SimulationConfig,
    "watchdog": WatchdogConfig,
    "recording": RecordingSettings,
    "logging": LoggingSettings,
    "startup": StartupSettings,
    "checkpoint": CheckpointSettings,
    "gnss_health": GnssHealthSettings,
    "nmea_output": NmeaSettings,
    "http_output": HttpSettings,
    "display": DisplaySettings,
    "width_pipeline": WidthPipelineConfig,
    "mapping": MappingSettings,
}


_SCHEMA = tomlschema.Schema(AppConfig, SECTIONS)


def schema_keys() -> tuple[str, ...]:
    """Every key of the schema as "section.key", in schema order."""
    return _SCHEMA.keys()


def key_spec(name: str) -> KeySpec:
    """The spec of "section.key"; KeyError if the schema has no such key."""
    return _SCHEMA.key_spec(name)


def default_config() -> AppConfig:
    """Every key at its default."""
    return AppConfig()


def load_config(path: str | Path) -> AppConfig:
    """Read and check a TOML file. Missing keys take their defaults; anything unknown is an error."""
    return loads_config(tomlschema.read_toml_file(path, "cannot read it"), str(Path(path)))


def loads_config(text: str, path: str = "<string>") -> AppConfig:
    """Parse TOML text (`path` only names it in errors)."""
    return config_from_dict(tomlschema.parse_toml(text, path, "is not valid TOML"), path)


def config_from_dict(data: Mapping[str, Any], path: str = "<dict>") -> AppConfig:
    """Check a parsed TOML document (sections of keys) and build the frozen config."""
    cfg = _SCHEMA.from_mapping(data, path)
    _check_across_keys(cfg, path)
    return cfg


def _check_across_keys(cfg: AppConfig, path: str) -> None:
    cfg.watchdog.check(path)
    cfg.recording.check(path)
    cfg.logging.check(path)
    cfg.startup.validate(path)
    cfg.checkpoint.validate(path)
    cfg.gnss_health.validate(path)
    cfg.nmea_output.check(path)
    cfg.http_output.check(path)
    cfg.width_pipeline.check(path)
    enabled = [name for name, src in (("camera", cfg.camera.source), ("gnss", cfg.gnss.source),
                                      ("imu", cfg.imu.source), ("wheel", cfg.wheel.source)) if src != "none"]
    cfg.watchdog.check_available(enabled, path)
    p = cfg.power
    if p.low_voltage_shutdown_v >= p.low_voltage_warn_v:
        raise ConfigError(path, f"must be below low_voltage_warn_v ({p.low_voltage_warn_v:g} V; "
                          f"got {p.low_voltage_shutdown_v:g} V)", section="power",
                          key="low_voltage_shutdown_v")
    imu = cfg.imu
    if (imu.source == "bno085" and imu.interface == "i2c" and p.monitor != "none"
            and imu.i2c_bus == p.i2c_bus and imu.i2c_address == p.i2c_address):
        raise ConfigError(path, f"collides with imu.i2c_address on bus {p.i2c_bus} "
                          f"({hex(p.i2c_address)})", section="power", key="i2c_address")


def with_values(cfg: AppConfig, **sections: Mapping[str, Any]) -> AppConfig:
    """A copy of `cfg` with some keys replaced, checked like a file: with_values(cfg, imu={...})."""
    merged = {name: {**{f.name: getattr(getattr(cfg, name), f.name)
                        for f in fields(SECTIONS[name])}, **dict(sections.get(name, {}))}
              for name in SECTIONS}
    for name in sections:
        if name not in SECTIONS:
            raise ConfigError("<override>", "unknown section", section=name)
    return config_from_dict(merged, "<override>")


def to_toml(cfg: AppConfig, sections: tuple[str, ...] | None = None) -> str:
    """The configuration as TOML text with each key's unit and doc as a comment. Floats are
    written exactly (shortest repr), so that the text reads back to the same config."""
    return _SCHEMA.render(cfg, sections, comments="inline", ndigits=None)


__all__ = ["AppConfig", "CameraConfig", "GnssConfig", "ImuConfig", "KeySpec", "LocalizationConfig", "MapConfig",
           "PerceptionConfig", "PowerConfig", "SimulationConfig", "WheelConfig",
           "SECTIONS", "VehicleConfig", "config_from_dict", "default_config", "format_value",
           "key_spec", "load_config", "loads_config", "schema_keys", "to_toml",
           "with_values"]
