//! Policies: upload, replace, delete, and a failed upload that changes nothing.

use super::*;

/// Upload, replace, delete; a failed upload leaves the registry exactly as it was; the API key
/// guards the mutations (Bearer or X-API-Key).
#[test]
fn upload_replace_delete_and_a_failed_upload_changes_nothing() {
    let small = small_policy(1);
    let s = TestServer::start(&[("base", &small)], &["--api-key", "s3cret"]);
    let auth = [("authorization", "Bearer s3cret")];
    let other = small_policy(9);
    let cat = categorical_policy();

    put(&s, "/v1/policies/up", &policy_bytes(&other), &[]).error(401, "unauthorized");
    put(&s, "/v1/policies/up", &policy_bytes(&other), &[("x-api-key", "nope")]).error(401, "unauthorized");
    assert_eq!(get(&s, "/v1/policies").json()["policies"].as_array().unwrap().len(), 1, "refused uploads add nothing");

    let created = put(&s, "/v1/policies/up", &policy_bytes(&other), &auth);
    assert_eq!(created.status, 201, "{}", created.text);
    let info = created.json();
    assert_eq!(info["id"], "up");
    assert_eq!(info["source"], "upload");
    let sha_before = info["sha256"].as_str().unwrap().to_string();
    let a = post_json(&s, "/v1/attack", &json!({"policy": "up", "observations": rows(2, 7, 1), "attack": "fgsm"}));
    assert_eq!(a.status, 200, "{}", a.text);
    let adv_before = a.json()["adversarial_observations"].clone();

    // Failed uploads: garbage, a truncated file, an empty body. Nothing changes.
    let good = policy_bytes(&cat);
    for bad in [b"garbage".to_vec(), good[..good.len() / 2].to_vec()] {
        let e = put(&s, "/v1/policies/up", &bad, &[("x-api-key", "s3cret")]).error(422, "policy_format");
        assert!(e["error"].as_str().unwrap().starts_with("policy file"), "{e}");
    }
    put(&s, "/v1/policies/up", b"", &auth).error(422, "policy_format");
    put(&s, "/v1/policies/..", &good, &auth);
    let e = put(&s, "/v1/policies/bad$id", &good, &auth).error(422, "invalid_input");
    assert_eq!(e["field"], "id");
    let list = get(&s, "/v1/policies").json();
    let ids: Vec<&str> = list["policies"].as_array().unwrap().iter().map(|p| p["id"].as_str().unwrap()).collect();
    assert_eq!(ids, vec!["base", "up"]);
    assert_eq!(get(&s, "/v1/policies/up").json()["sha256"], sha_before.as_str());
    let again = post_json(&s, "/v1/attack", &json!({"policy": "up", "observations": rows(2, 7, 1), "attack": "fgsm"})).json();
    assert_eq!(again["adversarial_observations"], adv_before, "the old version still serves");

    // Replace with a different policy: 200, new hash, new dims.
    let replaced = put(&s, "/v1/policies/up", &good, &auth);
    assert_eq!(replaced.status, 200, "{}", replaced.text);
    let r = replaced.json();
    assert_ne!(r["sha256"].as_str().unwrap(), sha_before);
    assert_eq!(r["distribution"], "categorical");
    assert_eq!(get(&s, "/v1/policies/up").json()["obs_dim"], 5);
    assert_eq!(post_json(&s, "/v1/act", &json!({"policy": "up", "observations": rows(1, 5, 1)})).status, 200);

    // Delete.
    delete(&s, "/v1/policies/up", &[]).error(401, "unauthorized");
    let d = delete(&s, "/v1/policies/up", &auth);
    assert_eq!(d.status, 204);
    get(&s, "/v1/policies/up").error(404, "policy_not_found");
    delete(&s, "/v1/policies/up", &auth).error(404, "policy_not_found");
    let e = post_json(&s, "/v1/attack", &json!({"policy": "up", "observations": rows(1, 5, 1), "attack": "fgsm"})).error(422, "unknown_name");
    assert!(e["error"].as_str().unwrap().contains("base"));
    assert_eq!(get(&s, "/info").json()["api_key_required"], true);
}
