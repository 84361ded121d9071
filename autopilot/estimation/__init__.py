"""State estimation: pose and body-frame velocity from position fixes and compass headings.

The controller needs eta and nu; the paper's Remark 2 derives speed by the difference quotient
of position. `KalmanEstimator` fuses that quotient into a constant-velocity Kalman filter
(filterpy); `InputKalmanEstimator` does the same with the controller's commanded acceleration
as a known input and a slowly varying bias acceleration in the state; `DifferenceEstimator` is
the raw quotient, kept as a baseline and fallback. Both filters also run per axis in plain
floats (decoupled.py, decoupled_input.py): those are what "kalman" and "kalman_input" build;
the filterpy classes (filterpy_reference.py) are their tested references.

Layout: protocol.py (what an estimator is), registry.py (the one name -> estimator table),
common.py (the clock and state constructors all filters share), integrity.py (the measurement
front end: gates, glitch episodes, resets, health).

Pure algorithm: no clocks, time arrives as arguments (seconds, monotonic). Non-finite inputs
are dropped and counted in `rejected_samples`; deciding what a dropout means is the
runtime's failsafe's job, the estimator only guarantees that NaN never enters its state.
"""
