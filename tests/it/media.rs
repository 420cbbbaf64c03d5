//! Episode videos (`PutEpisodeMedia`) over real loopback gRPC, a real SQLite file and data
//! directory, and the dashboard's video routes over real loopback HTTP: a whole upload in
//! several chunks, refusals that leave no row, file or temporary file, a stream cut in the
//! middle, the token, re-sent uploads, retention, and the file served with byte ranges.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use http_body_util::{BodyExt, Empty};
use hyper::body::Bytes;
use hyper::header::{self, HeaderMap};
use hyper::{Request, StatusCode};
use hyper_util::rt::TokioIo;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

use crate::common::*;
use uspc::worker;
use uspc_server::proto;
use uspc_server::proto::media_chunk::Part;
use uspc_store::Retention;
use uspc_web::dashboard::media::{SCRIPT, VIEW_CSP};

/// The real H.264 MP4 the browser test plays (made with PyAV; under 10 kB).
pub const FIXTURE: &[u8] = include_bytes!("../fixtures/episode.mp4");

/// `n` bytes that begin like an MP4 (an `ftyp` box), the rest a pattern.
pub fn fake_mp4(n: usize) -> Vec<u8> {
    let mut v = b"\0\0\0\x18ftypisom\0\0\x02\0isomiso2".to_vec();
    v.extend((0..n.saturating_sub(v.len())).map(|i| (i % 251) as u8));
    v.truncate(n);
    v
}

/// A header for `run` of round `round`, episode `episode`, declaring `size` bytes.
pub fn header(run: &str, round: u64, episode: u64, size: u64) -> proto::MediaHeader {
    proto::MediaHeader {
        run: run.into(),
        worker_id: "w0".into(),
        round_env_step: round,
        model_version: round / 10,
        episode,
        content_type: "video/mp4".into(),
        size,
        reward: 1.25,
        cost: episode as f64,
        steps: 40,
    }
}

fn head_msg(h: proto::MediaHeader) -> proto::MediaChunk {
    proto::MediaChunk {
        part: Some(Part::Header(h)),
    }
}

fn data_msg(b: &[u8]) -> proto::MediaChunk {
    proto::MediaChunk {
        part: Some(Part::Data(b.to_vec())),
    }
}

/// The header, then `bytes` in chunks of `chunk`.
pub fn messages(h: proto::MediaHeader, bytes: &[u8], chunk: usize) -> Vec<proto::MediaChunk> {
    let mut v = vec![head_msg(h)];
    v.extend(bytes.chunks(chunk).map(data_msg));
    v
}

/// Sends `msgs` as one stream.
pub async fn send(
    client: &mut worker::Client,
    msgs: Vec<proto::MediaChunk>,
) -> Result<proto::MediaInfo, tonic::Status> {
    client
        .put_episode_media(tokio_stream::iter(msgs))
        .await
        .map(|r| r.into_inner())
}

/// Every file under the data directory's `media/`, sorted.
fn media_files(app: &TestApp) -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out);
            } else {
                out.push(p);
            }
        }
    }
    let mut out = Vec::new();
    walk(&app.dir.path().join("data").join("media"), &mut out);
    out.sort();
    out
}

async fn run_id(app: &TestApp, name: &str) -> i64 {
    app.store().await.get_run_by_name(name).await.unwrap().id
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_upload_in_chunks_is_stored_whole_and_a_resend_is_a_duplicate() {
    let mut app = TestApp::spawn().await;
    app.create("v", "td3lag", SMALL).await;
    let bytes = fake_mp4((3 << 20) + 17);
    let msgs = messages(header("v", 200, 1, bytes.len() as u64), &bytes, 1 << 20);
    assert_eq!(msgs.len(), 5, "a header and four data messages");
    let info = send(&mut app.client, msgs.clone()).await.expect("stored");
    assert_eq!((info.bytes, info.duplicate), (bytes.len() as u64, false));

    let store = app.store().await;
    let run = run_id(&app, "v").await;
    let row = store.media(run, info.id).await.unwrap().expect("row");
    let m = &row.media;
    assert_eq!(
        (
            m.worker_id.as_str(),
            m.round_env_step,
            m.model_version,
            m.episode
        ),
        ("w0", 200, 20, 1)
    );
    assert_eq!((m.content_type.as_str(), m.steps), ("video/mp4", 40));
    assert_eq!((m.reward, m.cost, m.bytes), (1.25, 1.0, bytes.len() as u64));
    let path = app.dir.path().join("data").join(&m.path);
    assert_eq!(
        std::fs::read(&path).unwrap(),
        bytes,
        "the file is the bytes sent"
    );
    assert_eq!(
        media_files(&app),
        vec![path.clone()],
        "no temporary file is left"
    );
    assert_eq!(app.run("v").await.episode_media, 1);

    // A re-sent upload is answered from the row; the file is not rewritten.
    std::fs::write(&path, b"marker").unwrap();
    let again = send(&mut app.client, msgs).await.expect("duplicate");
    assert_eq!(
        (again.id, again.bytes, again.duplicate),
        (info.id, info.bytes, true)
    );
    assert_eq!(std::fs::read(&path).unwrap(), b"marker", "not rewritten");
    assert_eq!(store.media_count(run).await.unwrap(), 1);
    assert_eq!(media_files(&app), vec![path]);
    app.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_bad_upload_is_refused_and_leaves_nothing() {
    let mut app = TestApp::spawn().await;
    app.create("v", "td3lag", SMALL).await;
    let good = fake_mp4(1000);
    let h = || header("v", 100, 0, 1000);
    let with = |edit: fn(&mut proto::MediaHeader)| {
        let mut x = h();
        edit(&mut x);
        x
    };
    let big = fake_mp4((1 << 20) + 1);
    let cases: Vec<(&str, Vec<proto::MediaChunk>, Code)> = vec![
        (
            "declared too large",
            messages(with(|x| x.size = (64 << 20) + 1), &good, 500),
            Code::InvalidArgument,
        ),
        (
            "declared empty",
            messages(with(|x| x.size = 0), &[], 1),
            Code::InvalidArgument,
        ),
        (
            "more bytes than declared",
            messages(with(|x| x.size = 600), &good, 500),
            Code::InvalidArgument,
        ),
        (
            "fewer bytes than declared",
            messages(h(), &good[..700], 350),
            Code::InvalidArgument,
        ),
        (
            "no data at all",
            messages(h(), &[], 1),
            Code::InvalidArgument,
        ),
        (
            "a chunk over 1 MiB",
            messages(with(|x| x.size = 2 << 20), &big, big.len()),
            Code::InvalidArgument,
        ),
        (
            "wrong content type",
            messages(with(|x| x.content_type = "video/webm".into()), &good, 500),
            Code::InvalidArgument,
        ),
        (
            "not an MP4",
            messages(h(), &vec![7u8; 1000], 500),
            Code::InvalidArgument,
        ),
        (
            "too short for a signature",
            messages(with(|x| x.size = 5), &good[..5], 5),
            Code::InvalidArgument,
        ),
        (
            "unknown run",
            messages(with(|x| x.run = "nope".into()), &good, 500),
            Code::NotFound,
        ),
        (
            "empty worker id",
            messages(with(|x| x.worker_id.clear()), &good, 500),
            Code::InvalidArgument,
        ),
        (
            "a non-finite cost",
            messages(with(|x| x.cost = f64::NAN), &good, 500),
            Code::InvalidArgument,
        ),
        (
            "data before the header",
            vec![data_msg(&good), head_msg(h())],
            Code::InvalidArgument,
        ),
        ("an empty stream", vec![], Code::InvalidArgument),
        (
            "a message with no part",
            vec![proto::MediaChunk { part: None }],
            Code::InvalidArgument,
        ),
        (
            "a second header",
            {
                let mut m = messages(h(), &good[..500], 500);
                m.push(head_msg(h()));
                m
            },
            Code::InvalidArgument,
        ),
    ];
    let run = run_id(&app, "v").await;
    let store = app.store().await;
    for (what, msgs, code) in cases {
        let got = send(&mut app.client, msgs).await;
        let status = got.err().unwrap_or_else(|| panic!("{what}: accepted"));
        assert_eq!(status.code(), code, "{what}: {status:?}");
        assert_eq!(store.media_count(run).await.unwrap(), 0, "{what}: no row");
        assert_eq!(media_files(&app), Vec::<PathBuf>::new(), "{what}: no file");
    }
    // The same header with the right bytes is then stored.
    send(&mut app.client, messages(h(), &good, 300))
        .await
        .expect("stored");
    assert_eq!(store.media_count(run).await.unwrap(), 1);
    app.shutdown().await;
}

/// Polls `cond` until it holds (each look is cheap; only the bound, generous, is a time).
async fn eventually(what: &str, mut cond: impl FnMut() -> bool) {
    for _ in 0..3000 {
        if cond() {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("{what} did not happen within 30 s");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_cut_in_the_middle_removes_its_temporary_file() {
    let mut app = TestApp::spawn().await;
    app.create("v", "td3lag", SMALL).await;
    let bytes = fake_mp4(3000);
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let mut client = app.client.clone();
    let call = tokio::spawn(async move { client.put_episode_media(ReceiverStream::new(rx)).await });
    tx.send(head_msg(header("v", 100, 0, 3000))).await.unwrap();
    tx.send(data_msg(&bytes[..1000])).await.unwrap();
    tx.send(data_msg(&bytes[1000..2000])).await.unwrap();
    // The server has taken the first two chunks once its temporary file holds them.
    eventually("the temporary file filling", || {
        media_files(&app).iter().any(|p| {
            std::fs::metadata(p)
                .map(|m| m.len() == 2000)
                .unwrap_or(false)
        })
    })
    .await;
    let temp = media_files(&app);
    assert!(temp[0].to_string_lossy().ends_with(".part"), "{temp:?}");
    // Dropping the call resets the HTTP/2 stream: the server sees a transport error (or its
    // handler is dropped), never a clean end.
    call.abort();
    let _ = call.await;
    drop(tx);
    eventually("the temporary file's removal", || {
        media_files(&app).is_empty()
    })
    .await;
    let run = run_id(&app, "v").await;
    assert_eq!(app.store().await.media_count(run).await.unwrap(), 0);
    // The same upload, whole, is stored afterwards.
    let info = send(
        &mut app.client,
        messages(header("v", 100, 0, 3000), &bytes, 1000),
    )
    .await;
    assert!(!info.expect("stored").duplicate);
    app.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn retention_keeps_the_newest_rounds_rows_and_files() {
    let mut app = TestApp::spawn_with(|o| {
        o.retention = Retention {
            keep: 2,
            milestone_every: 0,
        };
    })
    .await;
    app.create("v", "td3lag", SMALL).await;
    let bytes = fake_mp4(500);
    for round in [100, 200, 300] {
        for episode in [0, 1] {
            let msgs = messages(header("v", round, episode, 500), &bytes, 200);
            send(&mut app.client, msgs).await.expect("stored");
        }
    }
    let run = run_id(&app, "v").await;
    let rows = app.store().await.media_list(run).await.unwrap();
    let kept: Vec<(u64, u64)> = rows
        .iter()
        .map(|r| (r.media.round_env_step, r.media.episode))
        .collect();
    assert_eq!(kept, [(200, 0), (200, 1), (300, 0), (300, 1)]);
    let mut want: Vec<PathBuf> = rows
        .iter()
        .map(|r| app.dir.path().join("data").join(&r.media.path))
        .collect();
    want.sort();
    assert_eq!(media_files(&app), want, "the first round's files are gone");
    assert_eq!(app.run("v").await.episode_media, 4);
    app.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_a_token_an_upload_without_it_is_refused() {
    let mut app =
        TestApp::spawn_with(|o| o.token = Some("correct-horse-battery-staple".into())).await;
    let url = format!("http://{}", app.server.grpc_addr);
    let mut authed = worker::connect(&url, Some("correct-horse-battery-staple"))
        .await
        .unwrap();
    authed
        .create_run(create_req("v", "td3lag", SMALL))
        .await
        .unwrap();
    let bytes = fake_mp4(800);
    let msgs = messages(header("v", 100, 0, 800), &bytes, 400);
    let refused = send(&mut app.client, msgs.clone()).await.unwrap_err();
    assert_eq!(refused.code(), Code::Unauthenticated, "{refused:?}");
    assert!(media_files(&app).is_empty());
    let info = send(&mut authed, msgs)
        .await
        .expect("stored with the token");
    assert!(!info.duplicate);
    app.shutdown().await;
}

/// The dashboard's video routes over real loopback HTTP/1.1.
mod over_http {
    use super::*;

    pub struct Resp {
        pub status: StatusCode,
        pub headers: HeaderMap,
        pub body: Vec<u8>,
    }

    impl Resp {
        pub fn text(&self) -> String {
            String::from_utf8_lossy(&self.body).into_owned()
        }

        pub fn header(&self, name: header::HeaderName) -> String {
            self.headers
                .get(name)
                .and_then(|v| v.to_str().ok())
                .unwrap_or("")
                .to_string()
        }
    }

    /// `GET path` on a fresh connection with these extra headers.
    pub async fn get(addr: SocketAddr, path: &str, extra: &[(&str, &str)]) -> Resp {
        let stream = tokio::net::TcpStream::connect(addr)
            .await
            .expect("connects");
        let (mut sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream))
            .await
            .expect("handshake");
        tokio::spawn(conn);
        let mut req = Request::get(path).header(header::HOST, addr.to_string());
        for (k, v) in extra {
            req = req.header(*k, *v);
        }
        let resp = sender
            .send_request(req.body(Empty::<Bytes>::new()).unwrap())
            .await
            .expect("response");
        let (status, headers) = (resp.status(), resp.headers().clone());
        let body = resp
            .into_body()
            .collect()
            .await
            .unwrap()
            .to_bytes()
            .to_vec();
        Resp {
            status,
            headers,
            body,
        }
    }

    /// A server with the dashboard on a loopback port (and `token`), holding runs `a` and `b`
    /// with the fixture uploaded to `b`: the server, the address, b's id and the video's id.
    pub async fn spawn(token: Option<&str>) -> (TestApp, SocketAddr, i64, i64) {
        let owned = token.map(String::from);
        let app = TestApp::spawn_with(|o| {
            o.http = Some(SocketAddr::from(([127, 0, 0, 1], 0)));
            o.token = owned;
        })
        .await;
        let addr = app.server.http_addr.expect("dashboard bound");
        let url = format!("http://{}", app.server.grpc_addr);
        let mut client = worker::connect(&url, token).await.unwrap();
        for name in ["a", "b"] {
            client
                .create_run(create_req(name, "td3lag", SMALL))
                .await
                .unwrap();
        }
        let msgs = messages(header("b", 100, 0, FIXTURE.len() as u64), FIXTURE, 4096);
        let info = send(&mut client, msgs).await.expect("stored");
        let b = app.store().await.get_run_by_name("b").await.unwrap().id;
        (app, addr, b, info.id)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_file_is_served_whole_or_by_range() {
        let (app, addr, b, id) = spawn(None).await;
        let n = FIXTURE.len();
        let url = format!("/runs/{b}/media/{id}.mp4");
        let whole = get(addr, &url, &[]).await;
        assert_eq!(whole.status, StatusCode::OK);
        assert_eq!(whole.header(header::CONTENT_TYPE), "video/mp4");
        assert_eq!(whole.header(header::ACCEPT_RANGES), "bytes");
        assert_eq!(whole.header(header::CONTENT_LENGTH), n.to_string());
        assert_eq!(whole.body, FIXTURE);
        let cases: [(&str, usize, usize); 4] = [
            ("bytes=0-99", 0, 99),
            ("bytes=100-", 100, n - 1),
            ("bytes=-100", n - 100, n - 1),
            ("bytes=5-99999999", 5, n - 1),
        ];
        for (range, start, end) in cases {
            let r = get(addr, &url, &[("range", range)]).await;
            assert_eq!(r.status, StatusCode::PARTIAL_CONTENT, "{range}");
            assert_eq!(
                r.header(header::CONTENT_RANGE),
                format!("bytes {start}-{end}/{n}")
            );
            assert_eq!(r.header(header::CONTENT_TYPE), "video/mp4");
            assert_eq!(r.body, &FIXTURE[start..=end], "{range}");
        }
        let past = get(addr, &url, &[("range", &format!("bytes={n}-"))]).await;
        assert_eq!(past.status, StatusCode::RANGE_NOT_SATISFIABLE);
        assert_eq!(past.header(header::CONTENT_RANGE), format!("bytes */{n}"));
        let odd = get(addr, &url, &[("range", "bytes=0-1,4-5")]).await;
        assert_eq!(
            (odd.status, odd.body.len()),
            (StatusCode::OK, n),
            "several ranges: whole"
        );
        app.shutdown().await;
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_run_page_lists_the_video_and_the_view_plays_it() {
        let (app, addr, b, id) = spawn(None).await;
        let page = get(addr, &format!("/runs/{b}"), &[]).await;
        assert_eq!(page.status, StatusCode::OK);
        let html = page.text();
        assert!(html.contains("<h2 id=\"videos\">Videos</h2>"), "{html}");
        assert!(html.contains(&format!("<tr data-media-id=\"{id}\" class=\"costliest\">")));
        assert!(html.contains(&format!("href=\"/runs/{b}/media/{id}\"")));
        assert!(
            !page
                .header(header::CONTENT_SECURITY_POLICY)
                .contains("media-src"),
            "other pages keep theirs"
        );

        let view = get(addr, &format!("/runs/{b}/media/{id}"), &[]).await;
        assert_eq!(view.status, StatusCode::OK);
        assert_eq!(view.header(header::CONTENT_SECURITY_POLICY), VIEW_CSP);
        let html = view.text();
        let src = format!("src=\"/runs/{b}/media/{id}.mp4\"");
        assert!(
            html.contains("<video id=\"episode-video\" controls preload=\"metadata\""),
            "{html}"
        );
        assert!(html.contains(&src), "{html}");
        let js = get(addr, "/static/media.js", &[]).await;
        assert_eq!((js.status, js.text()), (StatusCode::OK, SCRIPT.to_string()));

        for (path, status) in [
            (
                format!("/runs/{b}/media/{}", id + 1000),
                StatusCode::NOT_FOUND,
            ),
            (
                format!("/runs/{b}/media/{}.mp4", id + 1000),
                StatusCode::NOT_FOUND,
            ),
            (format!("/runs/{}/media/{id}", b - 1), StatusCode::NOT_FOUND),
            (
                format!("/runs/{}/media/{id}.mp4", b - 1),
                StatusCode::NOT_FOUND,
            ),
            (format!("/runs/999/media/{id}.mp4"), StatusCode::NOT_FOUND),
            (format!("/runs/{b}/media/x.mp4"), StatusCode::BAD_REQUEST),
        ] {
            assert_eq!(get(addr, &path, &[]).await.status, status, "{path}");
        }
        app.shutdown().await;
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_damaged_or_missing_file_is_a_clear_error() {
        let (app, addr, b, id) = spawn(None).await;
        let row = app.store().await.media(b, id).await.unwrap().unwrap();
        let path = app.dir.path().join("data").join(&row.media.path);
        std::fs::write(&path, &FIXTURE[..100]).unwrap();
        let view = get(addr, &format!("/runs/{b}/media/{id}"), &[]).await;
        assert_eq!(view.status, StatusCode::INTERNAL_SERVER_ERROR);
        assert!(
            view.text().contains("is damaged: 100 bytes where"),
            "{}",
            view.text()
        );
        assert!(!view.text().contains("<video"));
        std::fs::remove_file(&path).unwrap();
        let file = get(addr, &format!("/runs/{b}/media/{id}.mp4"), &[]).await;
        assert_eq!(file.status, StatusCode::INTERNAL_SERVER_ERROR);
        assert!(file.text().contains("is missing"), "{}", file.text());
        assert!(
            !file.text().contains(&*app.dir.path().to_string_lossy()),
            "no path"
        );
        app.shutdown().await;
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn with_a_token_the_file_needs_it_and_is_no_login_redirect() {
        let (app, addr, b, id) = spawn(Some("correct-horse-battery-staple")).await;
        let url = format!("/runs/{b}/media/{id}.mp4");
        let anon = get(addr, &url, &[]).await;
        assert_eq!(
            anon.status,
            StatusCode::UNAUTHORIZED,
            "an .mp4 is not a page"
        );
        let page = get(addr, &format!("/runs/{b}/media/{id}"), &[]).await;
        assert_eq!(page.status, StatusCode::SEE_OTHER, "the view is a page");
        let authed = get(
            addr,
            &url,
            &[
                ("authorization", "Bearer correct-horse-battery-staple"),
                ("range", "bytes=0-9"),
            ],
        )
        .await;
        assert_eq!(authed.status, StatusCode::PARTIAL_CONTENT);
        assert_eq!(authed.body, &FIXTURE[..10]);
        app.shutdown().await;
    }
}
