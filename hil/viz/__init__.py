"""Rerun for hil: live traces of the running stack, the arm in 3D, and the saved recording DIR/run.rrd.

`layout` names every entity path and timeline and builds the default blueprint; `columns` turns
numpy arrays into Arrow record batches (one `send_record_batch` for many entities); `signals` maps a
run's per-cycle arrays (traces.npz keys) to entities; `session` starts viewers, opens recordings and
writes, repairs and merges run.rrd. The monitor process (`hil.stack.monitor`) is the live source.
"""
