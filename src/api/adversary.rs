//! What the API says of a learned adversary (`GET /v1/adversaries`, `GET /v1/policies/{id}`):
//! the spec its file declares ([`crate::engine::adversary::AdversarySpec`]), as a wire type.

use crate::engine::adversary::AdversarySpec;
use serde::{Deserialize, Serialize};

/// What a learned adversary is: the attack that runs it, what it was trained for and against whom.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AdversaryInfo {
    /// `sa-rl` or `pa-ad`: the attack that runs it.
    pub kind: String,
    /// `reward` (it was trained to minimise the victim's return) or `cost` (to maximise its cost).
    pub objective: String,
    /// The ε it was trained with, in `budget_space` units.
    pub epsilon: f64,
    /// `raw` or `normalized`.
    pub budget_space: String,
    /// Hex SHA-256 of the victim policy file it was trained against.
    pub victim_sha256: String,
}

impl From<&AdversarySpec> for AdversaryInfo {
    fn from(s: &AdversarySpec) -> Self {
        AdversaryInfo {
            kind: s.kind.clone(),
            objective: s.objective.clone(),
            epsilon: s.epsilon,
            budget_space: s.budget_space.clone(),
            victim_sha256: s.victim_sha256.clone(),
        }
    }
}
