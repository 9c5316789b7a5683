"""Test instrument for tests/test_socketcan_vm.py, put on PYTHONPATH inside the VM only.

The stack logs which interface `auto` picked (hil.bus.open.resolve_interface) at INFO on the "hil.bus"
logger, but configures no logging, so the line goes nowhere. With HIL_BUS_CHOICE_LOG set, every Python
process started there appends those lines to that file, prefixed by its pid (which summary.json's
nodes[].pid names); warnings still go to stderr.
"""

import logging
import os

_path = os.environ.get("HIL_BUS_CHOICE_LOG")
if _path:
    _log = logging.getLogger("hil.bus")
    _log.setLevel(logging.INFO)
    _file = logging.FileHandler(_path, mode="a", encoding="utf-8")
    _file.setFormatter(logging.Formatter("%(process)d %(message)s"))
    _log.addHandler(_file)
    _err = logging.StreamHandler()
    _err.setLevel(logging.WARNING)
    _log.addHandler(_err)
