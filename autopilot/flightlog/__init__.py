"""The onboard flight log: ArduPilot DataFlash records (dataflash.py, records.py), a writer
thread (writer.py), the files under the state dir (store.py), and the daemon's recorder."""
