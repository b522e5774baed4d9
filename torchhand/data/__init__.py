"""Files and datasets: sequence and result files (HDF5), the frame-level Dataset."""
