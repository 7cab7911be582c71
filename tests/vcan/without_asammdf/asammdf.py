"""Stands in for asammdf inside the vcan VM, where no test writes or reads MDF 4.

python-can imports asammdf (and pandas) at ``import can`` whenever it is installed: about 1 s per
process on the host, over 10 s in the emulated guest, for every Python the VM tests start.
run_vm.sh puts this folder first on the guest's PYTHONPATH; python-can then takes MF4 support as
missing, exactly as without asammdf.
"""

raise ImportError("asammdf is kept out of the vcan VM (tests/vcan/without_asammdf)")
