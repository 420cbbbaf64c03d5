use super::*;

/// A file with an F32 `[2, 3]` tensor `w`, a U8 `[4]` tensor `flags`, a U64 `[2]` tensor `n`
/// and metadata `{"hdr": <json>, "plain": "x"}`.
fn sample_file() -> Vec<u8> {
    let w: Vec<u8> = (0..6)
        .flat_map(|i| (i as f32 * 0.5).to_le_bytes())
        .collect();
    let flags = vec![0u8, 1, 1, 0];
    let n: Vec<u8> = [7u64, u64::MAX]
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let views = vec![
        ("w", TensorView::new(Dtype::F32, vec![2, 3], &w).unwrap()),
        (
            "flags",
            TensorView::new(Dtype::U8, vec![4], &flags).unwrap(),
        ),
        ("n", TensorView::new(Dtype::U64, vec![2], &n).unwrap()),
    ];
    let meta = HashMap::from([
        ("hdr".to_string(), r#"{"a": 1, "b": [2, 3]}"#.to_string()),
        ("plain".to_string(), "x".to_string()),
    ]);
    safetensors::serialize(views, Some(meta)).unwrap()
}

/// What a lookup should give.
#[derive(Debug)]
enum Expect {
    /// The tensor, with this many bytes.
    Found(usize),
    /// The file does not parse at all.
    Framing,
    /// An `Error::Checkpoint` whose message contains this.
    Refused(&'static str),
}

#[test]
fn tensor_lookups_check_framing_name_dtype_and_shape() {
    let good = sample_file();
    let truncated = &good[..good.len() - 3];
    let cut_header = &good[..12];
    #[allow(clippy::type_complexity)]
    let cases: [(
        &str,
        &[u8],
        Option<&'static str>,
        &str,
        Dtype,
        Option<&[usize]>,
        Expect,
    ); 10] = [
        (
            "f32 with its shape",
            &good,
            None,
            "w",
            Dtype::F32,
            Some(&[2, 3]),
            Expect::Found(24),
        ),
        (
            "any shape",
            &good,
            None,
            "w",
            Dtype::F32,
            None,
            Expect::Found(24),
        ),
        (
            "u8 flags",
            &good,
            None,
            "flags",
            Dtype::U8,
            Some(&[4]),
            Expect::Found(4),
        ),
        (
            "truncated data",
            truncated,
            None,
            "w",
            Dtype::F32,
            None,
            Expect::Framing,
        ),
        (
            "truncated header",
            cut_header,
            None,
            "w",
            Dtype::F32,
            None,
            Expect::Framing,
        ),
        (
            "empty bytes",
            &[],
            None,
            "w",
            Dtype::F32,
            None,
            Expect::Framing,
        ),
        (
            "missing tensor",
            &good,
            None,
            "nope",
            Dtype::F32,
            None,
            Expect::Refused("missing tensor \"nope\""),
        ),
        (
            "wrong dtype",
            &good,
            None,
            "flags",
            Dtype::F32,
            None,
            Expect::Refused("tensor \"flags\" is U8 [4], expected F32"),
        ),
        (
            "wrong shape",
            &good,
            None,
            "w",
            Dtype::F32,
            Some(&[3, 2]),
            Expect::Refused("tensor \"w\" is F32 [2, 3], expected F32 [3, 2]"),
        ),
        (
            "label prefixes the message",
            &good,
            Some("replay buffer"),
            "nope",
            Dtype::U8,
            Some(&[1]),
            Expect::Refused("replay buffer: missing tensor \"nope\""),
        ),
    ];
    for (case, bytes, label, name, dtype, shape, expect) in cases {
        let got = TensorFile::parse(bytes, label)
            .map_err(|e| format!("framing: {e}"))
            .map(|f| f.tensor(name, dtype, shape).map(|t| t.data().len()));
        match (&expect, got) {
            (Expect::Found(n), Ok(Ok(len))) => assert_eq!(len, *n, "case {case:?}"),
            (Expect::Framing, Err(_)) => {}
            (Expect::Refused(msg), Ok(Err(Error::Checkpoint(m)))) => {
                assert!(
                    m.contains(msg),
                    "case {case:?}: message {m:?} lacks {msg:?}"
                );
            }
            (_, other) => panic!("case {case:?}: expected {expect:?}, got {other:?}"),
        }
    }
}

#[test]
fn metadata_and_json_headers() {
    #[derive(Debug, serde::Deserialize, PartialEq)]
    struct Hdr {
        a: u32,
        b: Vec<u32>,
    }
    let good = sample_file();
    let meta = read_metadata(&good).unwrap().expect("has metadata");
    assert_eq!(meta.get("plain").map(String::as_str), Some("x"));
    let hdr: Hdr = json_metadata(&good, "hdr").unwrap();
    assert_eq!(
        hdr,
        Hdr {
            a: 1,
            b: vec![2, 3]
        }
    );
    // (case, bytes, key, what the error must be)
    let truncated = &good[..10];
    type Case<'a> = (&'a str, &'a [u8], &'a str, fn(&Error) -> bool);
    let cases: [Case; 3] = [
        (
            "missing key",
            &good,
            "uspc",
            |e| matches!(e, Error::Checkpoint(m) if m == "no uspc header"),
        ),
        ("not json of that type", &good, "plain", |e| {
            matches!(e, Error::Json(_))
        }),
        ("truncated header", truncated, "hdr", |e| {
            matches!(e, Error::Safetensors(_))
        }),
    ];
    for (case, bytes, key, is_expected) in cases {
        match json_metadata::<Hdr>(bytes, key) {
            Err(e) => assert!(is_expected(&e), "case {case:?}: unexpected error {e}"),
            Ok(h) => panic!("case {case:?}: parsed {h:?}"),
        }
    }
    let empty = safetensors::serialize(Vec::<(&str, TensorView)>::new(), None).unwrap();
    assert_eq!(read_metadata(&empty).unwrap(), None);
}

#[test]
fn decoders_read_little_endian_values() {
    let good = sample_file();
    let f = TensorFile::parse(&good, None).unwrap();
    let w: Vec<f32> = f32s(f.tensor("w", Dtype::F32, None).unwrap().data()).collect();
    assert_eq!(w, vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.5]);
    let n: Vec<u64> = u64s(f.tensor("n", Dtype::U64, Some(&[2])).unwrap().data()).collect();
    assert_eq!(n, vec![7, u64::MAX]);
    let words = [1u32, 0xdead_beef];
    let bytes: Vec<u8> = words.iter().flat_map(|x| x.to_le_bytes()).collect();
    assert_eq!(u32s(&bytes).collect::<Vec<_>>(), words);
    assert_eq!(f.rows("w"), 2);
    assert_eq!(f.rows("nope"), 0);
}
