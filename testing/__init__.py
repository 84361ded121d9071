"""Support shared by the tests and the benchmarks (rigs that start vessels, ground-station
attackers, the CAN bus-load model, order statistics), so that neither imports the other."""
