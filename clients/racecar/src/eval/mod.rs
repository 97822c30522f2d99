//! Closed-loop evaluation through the attack service, and the divergence ablation.
