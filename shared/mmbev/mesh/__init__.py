"""Running the processes: the process table, supervisor, the service shell (servicekit) and its metrics."""
