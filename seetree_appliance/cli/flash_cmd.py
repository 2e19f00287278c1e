"""`seetree flash gnss`: configure the u-blox ZED-F9P over UBX (rate, NMEA messages, save to flash).

Parsers only; the handler imports pyserial and pyubx2 when it runs. See docs/sensors-gnss.md.
"""

from __future__ import annotations

import sys
import textwrap


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "flash", help="configure a sensor's own settings (the GNSS receiver over UBX)",
        description="Write a sensor's configuration into the device (docs/sensors-gnss.md).")
    sub = parser.add_subparsers(dest="flash_device", metavar="DEVICE")
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])

    gnss = sub.add_parser(
        "gnss", help="u-blox ZED-F9P: measurement rate, NMEA messages, save to flash",
        description="Sends three UBX CFG-VALSET messages (measurement rate; which NMEA messages "
                    "at which rate, the others off; high-precision NMEA), one at a time, waits for "
                    "each ACK/NAK and prints a line per message. Exits non-zero on a NAK or a "
                    "timeout. Stop the seetree service first: it holds the port.")
    gnss.add_argument("--port", required=False, help="serial port of the receiver, e.g. /dev/seetree-gnss "
                                                     "(required unless --dry-run)")
    gnss.add_argument("--baud", type=int, default=115200,
                      help="host baud rate for a UART link; USB ignores it (default: %(default)s)")
    gnss.add_argument("--rate-hz", type=float, default=10.0,
                      help="measurement and NMEA output rate, 1..25 Hz (default: %(default)s)")
    gnss.add_argument("--nmea", default="GGA,RMC,VTG,GST", metavar="MSG[:N],...",
                      help="NMEA messages to output, each every N-th epoch (default N=1); the other "
                           "standard messages are turned off (default: %(default)s)")
    gnss.add_argument("--interfaces", default="USB,UART1", metavar="IF,...",
                      help="receiver interfaces whose NMEA output is set: USB, UART1, UART2 "
                           "(default: %(default)s)")
    gnss.add_argument("--no-save", action="store_true",
                      help="RAM only: the settings are lost at the next power cycle (default: RAM+BBR+Flash)")
    gnss.add_argument("--no-high-precision", action="store_true",
                      help="leave CFG_NMEA_HIGHPREC alone (5 decimals of minutes, about 2 cm)")
    gnss.add_argument("--timeout-s", type=float, default=1.5,
                      help="how long to wait for each ACK/NAK (default: %(default)s)")
    gnss.add_argument("--dry-run", action="store_true",
                      help="print the messages (keys and bytes) without opening a port")
    gnss.set_defaults(func=_flash_gnss)


def _plan(args):
    from seetree_appliance.errors import SeeTreeError
    from seetree_appliance.sensors.ubx_config import (
        GnssConfigPlan,
        parse_interfaces,
        parse_nmea_spec,
    )

    try:
        return GnssConfigPlan(rate_hz=args.rate_hz, nmea=parse_nmea_spec(args.nmea),
                              interfaces=parse_interfaces(args.interfaces), save=not args.no_save,
                              high_precision=not args.no_high_precision)
    except ValueError as exc:
        raise SeeTreeError(f"flash gnss: {exc}") from None


def _keys_text(message) -> str:
    return ", ".join(f"{k}={v}" for k, v in message.items)


def _flash_gnss(args) -> int:
    from seetree_appliance.errors import DeviceError, SeeTreeError
    from seetree_appliance.sensors.ubx_config import apply_plan, layer_names

    plan = _plan(args)
    if args.timeout_s <= 0:
        raise SeeTreeError("flash gnss: --timeout-s must be > 0")
    messages = plan.messages()
    out = sys.stdout
    if args.dry_run:
        print(f"seetree flash gnss (dry run): {len(messages)} CFG-VALSET messages, layers {layer_names(plan.layers)}",
              file=out)
        for i, m in enumerate(messages, 1):
            print(f"  {i}/{len(messages)} {m.label}:", file=out)
            for line in textwrap.wrap(f"CFG-VALSET {_keys_text(m)}", 96):
                print(f"      {line}", file=out)
            for line in textwrap.wrap(m.serialize().hex(" "), 96):
                print(f"      {line}", file=out)
        return 0
    if not args.port:
        raise SeeTreeError("flash gnss: --port is required (e.g. --port /dev/seetree-gnss), or use --dry-run")

    import serial

    from seetree_appliance.sensors.gnss_nmea import describe_open_error

    device = f"gnss {args.port}"
    try:
        port = serial.Serial(args.port, args.baud, timeout=0.05, write_timeout=2.0, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as exc:
        problem, hint = describe_open_error(exc, args.port, args.baud)
        raise DeviceError(device, problem, hint=hint) from None
    print(f"seetree flash gnss: {args.port} at {args.baud} baud; writing to {layer_names(plan.layers)}", file=out)
    width = max(len(m.label) for m in messages)

    def report(i, result):
        m = result.message
        print(f"  {i + 1}/{len(messages)} {m.label:<{width}}  {result.outcome:<7} ({result.elapsed_s:.2f} s)",
              file=out)
        for line in textwrap.wrap(f"CFG-VALSET {_keys_text(m)}", 96):
            print(f"        {line}", file=out, flush=True)

    try:
        results = apply_plan(port, plan, args.timeout_s, report)
    except (serial.SerialException, OSError) as exc:
        raise DeviceError(device, f"the port failed while configuring ({exc})",
                          hint="Check the cable and run `seetree flash gnss` again; nothing is half-saved "
                               "beyond the messages reported ACK above.") from None
    finally:
        try:
            port.close()
        except (serial.SerialException, OSError):  # a vanished port; it is gone either way
            pass
    naks = [r.message.label for r in results if r.outcome == "NAK"]
    timeouts = [r.message.label for r in results if r.outcome == "timeout"]
    if naks:
        raise DeviceError(device, f"the receiver refused {len(naks)} of {len(results)} configuration messages "
                                  f"(NAK: {', '.join(naks)})",
                          hint="Check that it is a ZED-F9P with firmware that knows these keys (HPG 1.13 or "
                               "later); the messages answered ACK were applied.")
    if timeouts:
        raise DeviceError(device, f"no answer within {args.timeout_s:g} s to {len(timeouts)} of {len(results)} "
                                  f"configuration messages ({', '.join(timeouts)})",
                          hint="Check that --port is the u-blox receiver, that --baud matches its UART baud "
                               "(USB ignores it), that UBX input is enabled on that interface (on by default), "
                               "and that nothing else (the seetree service) is reading the port.")
    nmea = ", ".join(k if n == 1 else f"{k} every {n} epochs" for k, n in plan.nmea.items())
    print(f"configured: {plan.rate_hz:g} Hz ({plan.meas_ms} ms), NMEA {nmea} on {' and '.join(plan.interfaces)}"
          f"{', high-precision NMEA' if plan.high_precision else ''}; "
          + ("saved to flash (kept across power cycles)" if plan.save else "RAM only (lost at power-off)"),
          file=out)
    load = plan.nmea_bytes_per_s()
    if any(i.startswith("UART") for i in plan.interfaces) and load > 0.8 * args.baud / 10.0:
        print(f"warning: about {load:.0f} bytes/s of NMEA is more than 80% of a UART at {args.baud} baud; "
              "raise the receiver's UART baud (CFG_UART1_BAUDRATE) or lower the rate if you use UART.", file=out)
    return 0
