//! What the engine's wire types need for the OpenAPI document (feature `openapi`): the schema
//! derive, re-exported so that `src/engine` names no web crate, and the one schema a derive
//! cannot write.

use crate::engine::diagnostics::{Divergences, ObservationDiagnostics};
use utoipa::openapi::{schema::Object, RefOr, Schema};
use utoipa::PartialSchema;
pub use utoipa::ToSchema;

/// An observation's diagnostics are its [`Divergences`] flattened beside `nan_gradients`. A derive
/// publishes a flattened field as an `allOf`; the answer is one flat object, and so is this schema.
impl PartialSchema for ObservationDiagnostics {
    fn schema() -> RefOr<Schema> {
        let mut object = inline_object(Divergences::schema());
        let mut count = inline_object(u32::schema());
        count.description = Some("Steps skipped because the gradient held a NaN or infinity.".into());
        object.properties.insert("nan_gradients".into(), count.into());
        object.required.push("nan_gradients".into());
        object.description = Some("Diagnostics of one observation, in nats, clean P to adversarial Q.".into());
        object.into()
    }
}

impl ToSchema for ObservationDiagnostics {}

/// The object a derived struct or a primitive describes itself with (never a reference).
fn inline_object(schema: RefOr<Schema>) -> Object {
    match schema {
        RefOr::T(Schema::Object(object)) => object,
        _ => unreachable!("a struct's or a primitive's own schema is an inline object"),
    }
}
