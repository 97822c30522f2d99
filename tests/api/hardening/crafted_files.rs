//! More crafted pickles: cycles, zero and huge dimensions, stride 0, memo copies, shared keys and tensors.

use super::*;

/// A pickle whose `_rebuild_parameter` wraps itself (a cycle through a list), a tensor with a
/// dimension of 0 beside a huge one, a stride of 0, a STACK_GLOBAL that would copy a memoised
/// long string on every opcode, and a dict of many entries sharing one key and one tensor: each
/// is refused with a 4xx, quickly, the server alive and its memory flat.
#[test]
fn crafted_pickles_are_refused_quickly_with_memory_flat() {
    let (mut p, before) = paper_server(&[]);
    let base = p.rss_mb();
    let mut cases: Vec<(&str, Vec<u8>)> = Vec::new();
    // C = _rebuild_parameter(L); L.append(C); {"mean.0.weight": C}
    let mut cyc = vec![0x80, 0x02, b'}', b'('];
    binunicode(&mut cyc, "mean.0.weight");
    cyc.extend_from_slice(b"ctorch._utils\n_rebuild_parameter\n]q\x00(h\x00tRq\x010h\x00h\x01a0h\x01u.");
    cases.push(("parameter cycle", zip_stored(&[("archive/data.pkl", &cyc), ("archive/version", b"3\n")])));
    cases.push((
        "zero dimension",
        torch_zip(&[(
            "",
            vec![
                ("mean.0.weight", vec![0, 1_000_000_000], vec![]),
                ("mean.0.bias", vec![0], vec![]),
                ("mean.1.weight", vec![2, 0], vec![]),
                ("mean.1.bias", vec![2], vec![0.0, 0.0]),
                ("log_std", vec![2], vec![0.0, 0.0]),
            ],
        )]),
    ));
    // A long memoised string, then STACK_GLOBAL of it again and again.
    let mut sg = vec![0x80, 0x04, b'X'];
    sg.extend_from_slice(&(4u32 << 20).to_le_bytes());
    sg.resize(sg.len() + (4 << 20), b'a');
    sg.extend_from_slice(b"q\x00");
    for _ in 0..200 {
        sg.extend_from_slice(b"h\x00h\x00\x930");
    }
    sg.push(b'.');
    cases.push(("STACK_GLOBAL of a long string", zip_stored(&[("archive/data.pkl", &sg), ("archive/version", b"3\n")])));
    // 200 000 dict entries with one shared key and one shared tensor.
    let mut shared = vec![0x80, 0x02];
    binunicode(&mut shared, &"k".repeat(1000));
    shared.extend_from_slice(b"q\x00");
    pickle_tensor(&mut shared, "", "0", &[2]);
    // pickle_tensor pushed (name, tensor): drop the empty name, keep the tensor memoised.
    shared.extend_from_slice(b"q\x01");
    shared.extend_from_slice(b"0"); // the tensor
    shared.extend_from_slice(b"0"); // the empty name
    shared.extend_from_slice(b"}(");
    for _ in 0..200_000 {
        shared.extend_from_slice(b"h\x00h\x01");
    }
    shared.extend_from_slice(b"u.");
    let data: Vec<u8> = [1.0f32, 2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
    cases.push(("shared key and tensor", zip_stored(&[("archive/data.pkl", &shared), ("archive/data/0", &data), ("archive/version", b"3\n")])));
    // Stride 0: one stored float standing for a million.
    let mut st0 = vec![0x80, 0x02, b'}', b'('];
    binunicode(&mut st0, "mean.0.weight");
    st0.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n((");
    binunicode(&mut st0, "storage");
    st0.extend_from_slice(b"ctorch\nFloatStorage\n");
    binunicode(&mut st0, "0");
    binunicode(&mut st0, "cpu");
    st0.extend_from_slice(b"K\x01tQK\x00(J\x40\x42\x0f\x00t(K\x00t\x89ccollections\nOrderedDict\n)RtRu.");
    cases.push(("stride 0", zip_stored(&[("archive/data.pkl", &st0), ("archive/data/0", &data[..4]), ("archive/version", b"3\n")])));
    for (what, file) in cases {
        let t = Instant::now();
        let a = upload(&p.server, "evil", &file);
        assert!(a.status == 413 || a.status == 422, "{what}: {} {}", a.status, a.text);
        assert!(t.elapsed() < Duration::from_secs(60), "{what}: a hang guard, took {:?}", t.elapsed());
        assert!(p.alive(), "{what} killed the server");
    }
    assert!(p.peak_mb() < base + 250.0, "peak {} MB from {base} MB", p.peak_mb());
    assert_alive_and_same(&mut p, &before);
}
