"""``pointgrasp marlin-config``: the Marlin configuration for an arm, from its rig file."""

from __future__ import annotations

import argparse

from pointgrasp.cli import options

NAME = "marlin-config"
HELP = "print the Marlin configuration for an arm, derived from its rig file"
DESCRIPTION = """Print the Marlin 2.1 configuration that the VICRA driver expects for the
rig (its joints as the axes X, Y, Z in the rig's units, steps per unit, feedrates of 3x the
joints' max_speed, accelerations, the rig's limits as software endstops, the tool on servo 0
(D11) and the gripper on servo 1 (D6), EMERGENCY_PARSER, ADVANCED_OK, no extruder and no
heaters, axis directions). --format settings (the default) is the firmware bundle's
settings file, as its build.sh takes it; --format header gives the #define lines to paste
into Marlin's Configuration.h and Configuration_adv.h."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``marlin-config``; :func:`run` runs it."""
    parser.add_argument("--rig", required=True, metavar="vicra|FILE.yaml",
                        help="rig description: vicra or a rig YAML file with three joints")
    parser.add_argument("--format", choices=("settings", "header"), default="settings",
                        help="settings: the firmware bundle's settings file (default); "
                             "header: #define lines for Configuration.h / Configuration_adv.h")
    parser.add_argument("--no-advanced-ok", dest="advanced_ok", action="store_false",
                        help="leave ADVANCED_OK off (plain 'ok' replies)")


def run(args: argparse.Namespace) -> int:
    """Print the configuration on stdout; a bad rig file raises its :class:`RigError`."""
    from drivers.rigs import load_rig
    from drivers.robots.marlin_config import marlin_settings, render_header, render_settings

    rig = load_rig(args.rig)
    settings = marlin_settings(rig, advanced_ok=args.advanced_ok)
    title = f"Marlin 2.1.2.1 for rig {rig.name} (pointgrasp marlin-config --rig {args.rig})"
    render = render_header if args.format == "header" else render_settings
    print(render(settings, title), end="")
    return options.EXIT_OK
