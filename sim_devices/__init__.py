"""sim_devices package of nlos-lab."""
