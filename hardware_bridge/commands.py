"""Sub-commands of ``avo`` provided by hardware_bridge.

- ``avo can-check``: read-only check of the hand on a CAN bus (identity, status bits, report
  rate, positions within limits); exit 0 when all is well, 1 with the problems listed.
- ``avo hand pdControl|home|off``: the classic driver's ``lib_cmd`` words sent to the running
  driver node, which answers in its diagnostics: prints the result (and the servo state, the
  fault, the warnings); exit 0 when accepted, 1 when refused, 2 when no driver listens.
- ``avo hand-emulator``: the V4 firmware emulator standalone on a bus other processes can
  reach (``udp_multicast`` here, ``socketcan`` on a vcan device in a lab), with fault injection,
  for dry runs of a driver: ``python -m hardware_bridge.allegro_can`` with the same bus settings.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

from avo_core.cli import add_params, int_range, non_negative_float, positive_float


def _bus_args(p: argparse.ArgumentParser, default: str = "hardware.can.interface / channel") -> None:
    p.add_argument(
        "--params",
        metavar="FILE",
        default=None,
        help="YAML parameter file overriding any subset of the shipped config (avo_core/config/*.yaml); "
        "its hardware.can section names the bus",
    )
    p.add_argument("--interface", default=None, help=f"python-can interface (default {default})")
    p.add_argument("--channel", default=None, help="python-can channel (see --interface)")
    p.add_argument(
        "--port", type=int_range(1, 65535), default=None, help="UDP port for the udp_multicast interface"
    )


def _open(args: argparse.Namespace, cfg: dict):
    import can

    c = cfg["hardware"]["can"]
    interface = args.interface or c["interface"]
    channel = args.channel or c["channel"]
    kwargs = {"port": args.port} if args.port is not None else {}
    if interface == "udp_multicast":
        kwargs["receive_own_messages"] = False
    else:
        kwargs["bitrate"] = int(c["bitrate"])
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs), f"{interface}:{channel}"
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise SystemExit(f"avo: cannot open CAN {interface}:{channel}: {exc}") from None


def _can_check(args: argparse.Namespace) -> int:
    from avo_core.config import ConfigError, load_config
    from hardware_bridge.bus_check import check_bus

    try:
        cfg = load_config(args.params)
    except ConfigError as exc:
        print(f"avo can-check: {exc}", file=sys.stderr)
        return 2
    emulator = None
    if args.emulate:
        import uuid

        import can

        from hardware_bridge.emulator import HandEmulator

        channel = f"can-check-{uuid.uuid4().hex}"
        emulator = HandEmulator(cfg, interface="virtual", channel=channel).start()
        bus, where = can.Bus(interface="virtual", channel=channel), "the in-process emulator"
        channel, link = "the emulator's bus", None
    else:
        interface = args.interface or cfg["hardware"]["can"]["interface"]
        channel = args.channel or cfg["hardware"]["can"]["channel"]
        link = None
        if interface == "socketcan":
            from hardware_bridge.bus_check import link_problems, read_link

            link = link_problems(read_link(channel), channel, int(cfg["hardware"]["can"]["bitrate"]))
            if link and "no network interface" in link[0]:
                print(f"PROBLEM: {link[0]}\n1 problem(s)")
                return 1
        try:
            bus, where = _open(args, cfg)
        except SystemExit as exc:
            print(exc, file=sys.stderr)
            return 2
    try:
        print(f"checking the Allegro V4 on {where} for {args.duration} s (read-only: no servo, no torque)")
        stalls = emulator.position_stalls if emulator is not None else 0
        report = check_bus(bus, cfg, args.duration, channel=channel, link=link)
        if emulator is not None and emulator.position_stalls > stalls:
            # the emulator is a thread of this process: when this machine does not schedule it,
            # its position stream re-anchors and the rate measured is the machine's, not a hand's
            n = emulator.position_stalls - stalls
            report.problems = [
                p + f" (the in-process emulator was not scheduled for over 5 periods {n} time(s): "
                "this machine is busy; run the check again when it is quieter)"
                if p.startswith("position reports at")
                else p
                for p in report.problems
            ]
    finally:
        bus.shutdown()
        if emulator is not None:
            emulator.stop()
    for line in report.lines():
        print(line)
    return 0 if report.ok else 1


def _hand_emulator(args: argparse.Namespace) -> int:
    from avo_core.config import ConfigError, load_config
    from hardware_bridge.emulator import HandEmulator

    try:
        cfg = load_config(args.params)
    except ConfigError as exc:
        print(f"avo hand-emulator: {exc}", file=sys.stderr)
        return 2
    if args.interface is None:
        args.interface = "udp_multicast"
        args.channel = args.channel or "239.74.163.2"
    try:
        bus, where = _open(args, cfg)
    except SystemExit as exc:
        print(exc, file=sys.stderr)
        return 2
    emu = HandEmulator(cfg, bus=bus).start()
    stop = {"now": False}

    def on_signal(signum, frame):  # noqa: ARG001
        stop["now"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    print(f"Allegro V4 emulator on {where} (serial {emu.serial}); Ctrl-C to stop", flush=True)
    if args.stick_joint is not None:
        emu.stick_joint(args.stick_joint)
    t0 = time.monotonic()
    next_status = t0 + args.status_every
    last_drop = 0
    try:
        while not stop["now"]:
            now = time.monotonic() - t0
            if args.silent_after is not None and now >= args.silent_after:
                emu.set_silent(True)
            if args.drop_every and emu.position_sets_sent - last_drop >= args.drop_every:
                last_drop = emu.position_sets_sent
                emu.drop_frames(1)
            if args.duration is not None and now >= args.duration:
                break
            if time.monotonic() >= next_status:
                next_status += args.status_every
                q = emu.positions()
                print(
                    f"t={now:6.1f} s servo {'on ' if emu.servo_on else 'off'} period {emu.period_ms[0]} ms "
                    f"sets sent {emu.position_sets_sent} (stalls {emu.position_stalls}) "
                    f"torque frames {emu.torque_frames} "
                    f"q[0:4] {' '.join(f'{x:+.3f}' for x in q[:4])}",
                    flush=True,
                )
            time.sleep(0.003)
    finally:
        emu.stop()
        bus.shutdown()
    print(
        f"stopped after {emu.position_sets_sent} position sets ({emu.position_stalls} stalls), "
        f"{emu.torque_frames} torque frames",
        flush=True,
    )
    return 0


HAND_WORDS = ("pdControl", "home", "off")


def _hand(args: argparse.Namespace) -> int:
    from avo_core.config import ConfigError, load_config

    try:
        cfg = load_config(args.params)
    except ConfigError as exc:
        print(f"avo hand: {exc}", file=sys.stderr)
        return 2
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String

    from avo_rclpy import latched_qos, qos

    drv = cfg["hardware"]["driver"]
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("avo_hand_cli", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    latest: dict[str, dict[str, str]] = {}

    def on_status(msg: DiagnosticArray) -> None:
        for st in msg.status:
            if st.name == "allegro_can":
                latest["now"] = {kv.key: kv.value for kv in st.values} | {"message": st.message}

    node.create_subscription(DiagnosticArray, drv["diagnostics_topic"], on_status, latched_qos(1))
    pub = node.create_publisher(String, drv["lib_cmd_topic"], qos(10, True))

    def spin_until(cond, seconds: float) -> bool:
        end = time.monotonic() + seconds
        while not cond():
            if time.monotonic() > end:
                return False
            executor.spin_once(timeout_sec=0.02)
        return True

    try:
        if not spin_until(lambda: pub.get_subscription_count() > 0 and "now" in latest, args.timeout):
            print(
                f"avo hand: no Allegro driver answers on {drv['lib_cmd_topic']} / {drv['diagnostics_topic']} "
                f"within {args.timeout:g} s; is `avo launch hardware` (or hardware_bridge.allegro_can) "
                "running?",
                file=sys.stderr,
            )
            return 2
        before = int(latest["now"].get("lib_cmd_count", "0"))
        pub.publish(String(data=args.word))
        if not spin_until(lambda: int(latest["now"].get("lib_cmd_count", "0")) > before, args.timeout):
            print(
                f"avo hand: the driver did not answer {args.word!r} within {args.timeout:g} s",
                file=sys.stderr,
            )
            return 2
        st = latest["now"]
        print(st.get("lib_cmd_result", ""))
        print(f"servos {st.get('servos', '?')}" + (f", fault: {st['fault']}" if st.get("fault") else ""))
        if st.get("warnings"):
            print(f"warnings: {st['warnings']}")
        return 0 if ": ok: " in st.get("lib_cmd_result", "") else 1
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``can-check``, ``hand`` and ``hand-emulator`` to the ``avo`` parser."""
    p = sub.add_parser(
        "hand",
        help="send pdControl, home or off to the running Allegro driver (the classic lib_cmd)",
        description="pdControl: servos on, hold the measured position (re-arms after a fault); home: servos "
        "on, move to hardware.driver.home; off: zero torque, servos off (fingers go limp).",
    )
    p.add_argument("word", choices=HAND_WORDS, help="the lib_cmd word")
    add_params(p)
    p.add_argument("--timeout", type=positive_float, default=5.0, help="seconds to wait for the driver")
    p.set_defaults(func=_hand)

    p = sub.add_parser(
        "can-check",
        help="read-only check of the Allegro hand on a CAN bus",
        description="Listen on the bus for --duration seconds without commanding anything (no servo, no "
        "torque): which fingers report positions, at what rate, whether the joints are within their "
        "limits and whether another controller is sending torques. --emulate checks the in-process "
        "firmware emulator instead, to try the command without a hand.",
    )
    _bus_args(p)
    p.add_argument("--duration", type=positive_float, default=2.0, help="seconds of measuring (default 2)")
    p.add_argument("--emulate", action="store_true", help="check the in-process emulator instead of a bus")
    p.set_defaults(func=_can_check)

    p = sub.add_parser(
        "hand-emulator",
        help="run the Allegro V4 firmware emulator on a CAN bus",
        description="Point a driver at the same bus, e.g. hardware.can.interface: udp_multicast, "
        "channel: 239.74.163.2 in its --params file (or socketcan on a vcan device).",
    )
    _bus_args(p, "udp_multicast on group 239.74.163.2")
    p.add_argument("--duration", type=positive_float, default=None, help="stop after this many seconds")
    p.add_argument("--status-every", type=positive_float, default=1.0, help="seconds between status lines")
    p.add_argument(
        "--silent-after", type=non_negative_float, default=None, help="go silent after this many seconds"
    )
    p.add_argument(
        "--stick-joint", type=int_range(0, 15), default=None, help="joint index 0-15 that never moves"
    )
    p.add_argument(
        "--drop-every",
        type=int_range(0),
        default=0,
        help="drop one position frame every N report sets (0: none)",
    )
    p.set_defaults(func=_hand_emulator)
