use super::super::fixtures::*;
use super::super::Batch;
use super::*;
use safetensors::tensor::SafeTensors;

/// `a` written to safetensors and read back.
fn round_trip(a: &ReplayBuffer) -> ReplayBuffer {
    let bytes = a.to_safetensors().expect("serialise");
    ReplayBuffer::from_safetensors(&bytes).expect("restore")
}

/// `round_trip` after one `draw` from `a` if it holds rows, which leaves the saved RNG word
/// position mid-block rather than at a block boundary.
fn round_trip_mid_block(
    a: &mut ReplayBuffer,
    draw: impl FnOnce(&mut ReplayBuffer) -> Result<()>,
) -> ReplayBuffer {
    if !a.is_empty() {
        draw(a).expect("valid");
    }
    round_trip(a)
}

/// Whether reading `bytes` back fails with a checkpoint error.
fn is_ckpt(bytes: &[u8]) -> bool {
    matches!(
        ReplayBuffer::from_safetensors(bytes),
        Err(Error::Checkpoint(_))
    )
}

#[test]
fn a_cleared_and_refilled_buffer_round_trips_with_its_streams() {
    for (cap, before, after) in [(16, 9, 5), (16, 40, 3), (16, 5, 0)] {
        let mut a = filled(cap, before, 3);
        a.clear();
        assert!(a.is_empty());
        let refill = filled(cap, after, 4);
        for slot in refill.slots_in_order() {
            let stream = refill.stream_of(slot).expect("stored");
            a.push_stream(stream, &refill.get(slot).expect("stored"))
                .expect("push");
        }
        let b = round_trip(&a);
        assert_eq!(b.len(), after, "cap {cap}, {before} then {after}");
        for slot in 0..after {
            assert_eq!(b.get(slot), a.get(slot), "slot {slot}");
            assert_eq!(b.stream_of(slot), a.stream_of(slot), "slot {slot}");
        }
    }
}

#[test]
fn safetensors_round_trip_restores_contents_and_rng() {
    for (cap, n) in [(16, 0), (16, 9), (16, 16), (16, 37)] {
        let mut a = filled(cap, n, 42);
        let mut batch_a = Batch::new(&D, 32);
        let mut b = round_trip_mid_block(&mut a, |a| a.sample_into(&mut batch_a));
        assert_eq!(b.dims(), a.dims());
        assert_eq!(
            (b.capacity(), b.len(), b.cursor, b.total_inserted()),
            (a.capacity(), a.len(), a.cursor, a.total_inserted())
        );
        let l = a.len();
        assert_eq!(b.obs[..l * D.obs_dim], a.obs[..l * D.obs_dim]);
        assert_eq!(b.act[..l * D.act_dim], a.act[..l * D.act_dim]);
        assert_eq!(b.reward[..l], a.reward[..l]);
        assert_eq!(b.costs[..l * D.num_costs], a.costs[..l * D.num_costs]);
        assert_eq!(b.next_obs[..l * D.obs_dim], a.next_obs[..l * D.obs_dim]);
        assert_eq!(b.terminated[..l], a.terminated[..l]);
        assert_eq!(b.truncated[..l], a.truncated[..l]);
        if n == 0 {
            assert!(b.is_empty());
            continue;
        }
        let mut batch_b = Batch::new(&D, 32);
        for _ in 0..5 {
            a.sample_into(&mut batch_a).expect("valid");
            b.sample_into(&mut batch_b).expect("valid");
            assert_eq!(batch_a, batch_b);
        }
        // Continuing to push behaves identically too (same overwrite slot).
        let extra = pattern(1000, &D);
        a.push(&tr(&extra)).expect("valid");
        b.push(&tr(&extra)).expect("valid");
        assert_eq!(a.reward, b.reward);
        a.sample_into(&mut batch_a).expect("valid");
        b.sample_into(&mut batch_b).expect("valid");
        assert_eq!(batch_a, batch_b);
    }
}

#[test]
fn malformed_safetensors_are_checkpoint_errors() {
    let a = filled(8, 5, 1);
    let bytes = a.to_safetensors().expect("serialise");
    assert!(is_ckpt(&[]));
    assert!(is_ckpt(&bytes[..bytes.len() - 3]));
    assert!(is_ckpt(b"not a safetensors file at all"));
    // Re-write with one metadata field broken at a time.
    let st = SafeTensors::deserialize(&bytes).expect("valid");
    let (_, header) = SafeTensors::read_metadata(&bytes).expect("valid");
    let meta = header.metadata().clone().expect("has metadata");
    let tensors = st.tensors();
    let rewrite = |key: &str, val: Option<&str>| {
        let mut m = meta.clone();
        match val {
            Some(v) => m.insert(key.to_string(), v.to_string()),
            None => m.remove(key),
        };
        safetensors::serialize(tensors.iter().map(|(n, t)| (n.clone(), t.clone())), Some(m))
            .expect("serialise")
    };
    for (k, v) in [
        ("format", Some("other")),
        ("len", Some("6")),
        ("len", Some("x")),
        ("cursor", Some("3")),
        ("capacity", Some("0")),
        ("total_inserted", Some("4")),
        ("rng_seed", Some("zz")),
        ("rng_word_pos", None),
        ("obs_dim", Some("4")),
    ] {
        assert!(is_ckpt(&rewrite(k, v)), "{k}={v:?}");
    }
    // Non-finite stored value.
    let mut obs = st.tensor("obs").expect("has obs").data().to_vec();
    obs[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    let shape = st.tensor("obs").expect("has obs").shape().to_vec();
    let nan_obs = TensorView::new(Dtype::F32, shape, &obs).expect("view");
    let with_nan = safetensors::serialize(
        tensors.iter().map(|(n, t)| {
            (
                n.clone(),
                if n == "obs" {
                    nan_obs.clone()
                } else {
                    t.clone()
                },
            )
        }),
        Some(meta.clone()),
    )
    .expect("serialise");
    assert!(is_ckpt(&with_nan));
    // The untouched bytes still restore.
    assert!(ReplayBuffer::from_safetensors(&rewrite("format", Some(FORMAT))).is_ok());
}

#[test]
fn safetensors_round_trip_preserves_nstep_sampling() {
    for (cap, n) in [(16, 0), (16, 9), (16, 16), (16, 45)] {
        let mut a = streamed(cap, n, 21);
        let mut ba = Batch::new(&D, 32);
        let mut b = round_trip_mid_block(&mut a, |a| a.sample_nstep_into(&mut ba, 3, 0.9));
        assert_eq!(b.stream, a.stream);
        assert_eq!(b.serial[..a.len()], a.serial[..a.len()]);
        assert_eq!(b.next_in_stream, a.next_in_stream);
        assert_eq!(b.next_serial, a.next_serial);
        assert_eq!(b.last_in_stream, a.last_in_stream);
        if n == 0 {
            assert!(b.is_empty());
            continue;
        }
        let mut bb = Batch::new(&D, 32);
        for k in 0..6 {
            a.sample_nstep_into(&mut ba, 1 + k % 4, 0.9).expect("valid");
            b.sample_nstep_into(&mut bb, 1 + k % 4, 0.9).expect("valid");
            assert_eq!(ba, bb);
        }
        // Pushing more links identically (the stream map came back too).
        for k in n..n + 5 {
            let s = (k * 7 % 3) as u32;
            let o = step(k, s, k as f32, false, false);
            a.push_stream(s, &tr(&o)).expect("valid");
            b.push_stream(s, &tr(&o)).expect("valid");
        }
        assert_eq!(a.next_in_stream, b.next_in_stream);
        a.sample_nstep_into(&mut ba, 3, 0.5).expect("valid");
        b.sample_nstep_into(&mut bb, 3, 0.5).expect("valid");
        assert_eq!(ba, bb);
    }
}

/// Rewrite `bytes` with `drop` tensors removed, `replace` tensors substituted and metadata
/// `key` set to `val`.
fn rewrite(
    bytes: &[u8],
    drop: &[&str],
    replace: Option<(&str, Dtype, Vec<usize>, Vec<u8>)>,
    meta_kv: Option<(&str, &str)>,
) -> Vec<u8> {
    let st = SafeTensors::deserialize(bytes).expect("valid");
    let (_, header) = SafeTensors::read_metadata(bytes).expect("valid");
    let mut meta = header.metadata().clone().expect("has metadata");
    if let Some((k, v)) = meta_kv {
        meta.insert(k.to_string(), v.to_string());
    }
    let repl = replace
        .as_ref()
        .map(|(n, dt, sh, data)| (*n, TensorView::new(*dt, sh.clone(), data).expect("view")));
    let tensors: Vec<(String, TensorView)> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| !drop.contains(&n.as_str()))
        .map(|(n, t)| match &repl {
            Some((rn, rt)) if *rn == n => (n, rt.clone()),
            _ => (n, t),
        })
        .collect();
    safetensors::serialize(tensors, Some(meta)).expect("serialise")
}

#[test]
fn version_one_files_restore_without_links() {
    let mut a = streamed(16, 40, 4);
    let bytes = a.to_safetensors().expect("serialise");
    let new = [
        "stream",
        "serial",
        "next_in_stream",
        "next_serial",
        "stream_last",
    ];
    let v1 = rewrite(&bytes, &new, None, Some(("version", "1")));
    let mut b = ReplayBuffer::from_safetensors(&v1).expect("v1 restores");
    // Serials are derived from the counters and match what the writer had.
    assert_eq!(b.serial, a.serial);
    assert!(b.next_in_stream.iter().all(|&l| l == NO_LINK));
    let (mut ba, mut bb) = (Batch::new(&D, 64), Batch::new(&D, 64));
    a.sample_into(&mut ba).expect("valid");
    b.sample_into(&mut bb).expect("valid");
    assert_eq!(ba, bb);
    // Without links every n-step row is the 1-step row.
    let mut b1 = b.clone();
    b.sample_nstep_into(&mut bb, 3, 0.5).expect("valid");
    b1.sample_into(&mut ba).expect("valid");
    assert!(bb.discount.iter().all(|&g| g == 0.5));
    bb.discount = ba.discount.clone();
    assert_eq!(ba, bb);
    // Unknown versions, and v2 files missing the new tensors, are rejected.
    assert!(is_ckpt(&rewrite(&bytes, &[], None, Some(("version", "3")))));
    for name in new {
        assert!(is_ckpt(&rewrite(&bytes, &[name], None, None)), "{name}");
    }
}

#[test]
fn inconsistent_stream_bookkeeping_is_a_checkpoint_error() {
    let a = streamed(8, 20, 4);
    let bytes = a.to_safetensors().expect("serialise");
    let u64s = |v: &[u64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let u32s = |v: &[u32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let len = a.len();
    let mut serial = a.serial[..len].to_vec();
    serial[3] += 1;
    let mut links = a.next_in_stream[..len].to_vec();
    let linked = links.iter().position(|&l| l != NO_LINK).expect("some link");
    links[linked] = (links[linked] + 1) % len as u32;
    let mut streams = a.stream[..len].to_vec();
    streams[linked] += 1;
    let map_rows = a.last_in_stream.len();
    let bad_map = vec![0u64; map_rows * 3];
    for (name, dt, data) in [
        ("serial", Dtype::U64, u64s(&serial)),
        ("next_in_stream", Dtype::U32, u32s(&links)),
        ("stream", Dtype::U32, u32s(&streams)),
    ] {
        let shape = vec![len];
        assert!(
            is_ckpt(&rewrite(&bytes, &[], Some((name, dt, shape, data)), None)),
            "{name}"
        );
    }
    let map = rewrite(
        &bytes,
        &[],
        Some(("stream_last", Dtype::U64, vec![map_rows, 3], u64s(&bad_map))),
        None,
    );
    assert!(is_ckpt(&map));
    let wrong_dtype = rewrite(
        &bytes,
        &[],
        Some(("serial", Dtype::U32, vec![len], u32s(&vec![0; len]))),
        None,
    );
    assert!(is_ckpt(&wrong_dtype));
    assert!(ReplayBuffer::from_safetensors(&rewrite(&bytes, &[], None, None)).is_ok());
}
