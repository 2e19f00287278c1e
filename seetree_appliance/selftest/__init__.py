"""Self-tests of the running appliance on its simulated devices (`seetree selftest ...`)."""
