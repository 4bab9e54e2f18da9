"""`visform bench`: the performance suite."""
