"""`safectrl bench`: environment, filter, critic, MPC, SER and RL benchmarks."""
