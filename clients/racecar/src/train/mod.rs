//! TRPO training of the racecar policies (clean and PGD-adversarial), written by the training work.
