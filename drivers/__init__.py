"""drivers package of nlos-lab."""
