"""ui package of nlos-lab."""
