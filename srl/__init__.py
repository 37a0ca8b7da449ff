"""srl: visual, sparse-reward RL: a DrQ-v2 pixel agent with pluggable representation losses and meta-RL beliefs."""
