"""SocketCAN on a real Linux CAN stack: the VM runner (socketcan_vm.py) and the tests it runs (test_vcan.py)."""
