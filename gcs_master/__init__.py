"""What only the GCS adds to the agent: the master lockdown policy and operator constraints."""
