//! Viewer layouts and headless screenshots.
//!
//! One [`Node`] tree describes a recording's layout twice: as the Rerun blueprint stored first in
//! the `.rrd` (so the viewer opens with it, no layout to arrange), and as the rectangles its views
//! occupy in the viewer's window, so that a screenshot of the headless viewer ([`screenshot`]) can
//! be checked view by view ([`check_screenshot`]): an image view must show a picture, a 3D view or
//! a plot the colour its data is drawn in.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use re_sdk::blueprint::Blueprint;

use crate::{Error, Result};

mod layout;
pub use layout::{Expect, Kind, Node, Rect, Split, ViewSpec, include};

/// The window size of [`screenshot`], in points.
pub const WINDOW: (u32, u32) = (1600, 1000);

/// Asks the viewer for screenshots until two in a row are identical (every recording loaded, the
/// time cursor at rest; and, when a fifth argument names a picture, different from it: a new
/// layout applied), then keeps that one. Runs with the Python of the `rerun-sdk` package
/// whose `rerun` is used (its `ViewerClient`, the only client of the viewer's screenshot call).
const SETTLE: &str = r#"
import os, sys, time
from rerun.experimental import ViewerClient
port, prefix, out, limit = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
# A picture the settled one must differ from (the previous layout's, after a new blueprint).
before = open(sys.argv[5], "rb").read() if len(sys.argv) > 5 else None
t0 = time.time()
client = None
while client is None:
    try:
        client = ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy")
    except Exception as e:
        if time.time() - t0 > 60:
            sys.exit(f"cannot connect to the viewer on port {port}: {e}")
        time.sleep(0.5)
previous, k = None, 0
while True:
    shot = f"{prefix}-{k}.png"
    k += 1
    try:
        client.save_screenshot(shot)
    except Exception as e:
        # A new name for the next try: this request may still be written later.
        if time.time() - t0 > limit:
            sys.exit(f"the viewer took no screenshot: {e}")
        time.sleep(1)
        continue
    # The viewer writes the file after the call returns: wait for the PNG's end chunk.
    data = None
    for _ in range(600):
        if os.path.exists(shot):
            data = open(shot, "rb").read()
            if data.endswith(b"IEND\xaeB`\x82"):
                break
        data = None
        time.sleep(0.1)
    if data is not None and data == previous and data != before:
        # The bytes checked, not the file again (written to a temporary name, then renamed).
        with open(out + ".partial", "wb") as f:
            f.write(data)
        os.replace(out + ".partial", out)
        break
    if time.time() - t0 > limit:
        sys.exit(f"the viewer's picture did not settle within {limit:.0f} s")
    previous = data
    time.sleep(2)
"#;

/// The Python interpreter of the `rerun` CLI: the `rerun-sdk` package installs `rerun` as a Python
/// script, whose first line names it.
fn python_of(rerun: &Path) -> Result<PathBuf> {
    let resolved = if rerun.components().count() > 1 {
        rerun.to_path_buf()
    } else {
        std::env::var_os("PATH")
            .and_then(|p| {
                std::env::split_paths(&p)
                    .map(|d| d.join(rerun))
                    .find(|c| c.is_file())
            })
            .unwrap_or_else(|| rerun.to_path_buf())
    };
    let head = std::fs::read(&resolved).map_err(|e| Error::io(&resolved, e))?;
    let first = head.split(|b| *b == b'\n').next().unwrap_or_default();
    let text = String::from_utf8_lossy(first);
    match text.strip_prefix("#!") {
        Some(interp) if interp.contains("python") => Ok(PathBuf::from(
            interp.split_whitespace().next().unwrap_or("python3"),
        )),
        _ => Err(Error::Other(format!(
            "{}: not the rerun-sdk Python package's `rerun` (screenshots need its Python client): pip install rerun-sdk==0.36.3",
            resolved.display()
        ))),
    }
}

/// A child process killed when dropped, with every process of its group: the SDK's `rerun` is a
/// Python wrapper that starts the native viewer as its child, which must not outlive it.
struct Killed(Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-KILL", "--"])
            .arg(format!("-{}", self.0.id()))
            .stderr(Stdio::null())
            .status();
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Renders `recordings` in the real Rerun viewer (`rerun`, the CLI of the SDK version relockit
/// writes), headless (no window or X server; a Vulkan driver, e.g. Mesa's software `lavapipe`,
/// renders), and writes what it shows once every recording is loaded to `png`. The viewer's
/// config and caches go to a temporary folder, so nothing under the home folder changes.
pub fn screenshot(rerun: &Path, recordings: &[PathBuf], png: &Path) -> Result<()> {
    in_viewer_home(|home| run_viewer(rerun, recordings, png, &[], home))
}

/// As [`screenshot`] for one recording, then once more for each `(layout, png)` of `more`: the
/// layout is sent to the running viewer as the active blueprint of the recording's application
/// (so the recording loads once), and the picture is taken when it has changed and settled. For
/// the views a layout keeps in hidden tabs ([`Node::tab_variants`]).
pub fn screenshot_layouts(
    rerun: &Path,
    recording: &Path,
    png: &Path,
    timeline: &str,
    more: &[(Node, PathBuf)],
) -> Result<()> {
    let sends: Vec<(Blueprint, PathBuf)> = more
        .iter()
        .map(|(n, p)| (n.blueprint(timeline), p.clone()))
        .collect();
    in_viewer_home(|home| run_viewer(rerun, &[recording.to_path_buf()], png, &sends, home))
}

fn in_viewer_home(f: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    static COUNT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let home = std::env::temp_dir().join(format!(
        "relockit-viewer-{}-{}",
        std::process::id(),
        COUNT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&home);
    std::fs::create_dir_all(&home).map_err(|e| Error::io(&home, e))?;
    let result = f(&home);
    let _ = std::fs::remove_dir_all(&home);
    result
}

/// The application and recording of an `.rrd`: the store of its first recording message.
fn store_of(rrd: &Path) -> Result<re_sdk::StoreId> {
    use re_sdk::external::re_log_encoding::DecoderApp;
    let file = std::fs::File::open(rrd).map_err(|e| Error::io(rrd, e))?;
    for msg in DecoderApp::decode_lazy(std::io::BufReader::new(file)) {
        let msg = msg.map_err(|e| Error::Other(format!("{}: {e}", rrd.display())))?;
        if msg.store_id().is_recording() {
            return Ok(msg.store_id().clone());
        }
    }
    Err(Error::Other(format!(
        "{}: no recording in the file",
        rrd.display()
    )))
}

/// The rows logged to each entity of an `.rrd`'s recording (its blueprint left out), e.g. to
/// check that a resumed stage's recording still holds the work of the earlier run.
pub fn entity_rows(rrd: &Path) -> Result<BTreeMap<String, usize>> {
    use re_sdk::external::re_log_encoding::DecoderApp;
    use re_sdk::log::{Chunk, LogMsg};
    let bad = |e: String| Error::Other(format!("{}: {e}", rrd.display()));
    let file = std::fs::File::open(rrd).map_err(|e| Error::io(rrd, e))?;
    let mut rows = BTreeMap::new();
    for msg in DecoderApp::decode_lazy(std::io::BufReader::new(file)) {
        if let LogMsg::ArrowMsg(store, arrow) = msg.map_err(|e| bad(e.to_string()))?
            && store.is_recording()
        {
            let chunk = Chunk::from_arrow_msg(&arrow).map_err(|e| bad(e.to_string()))?;
            *rows.entry(chunk.entity_path().to_string()).or_insert(0) += chunk.num_rows();
        }
    }
    Ok(rows)
}

/// Makes `blueprint` the active layout of `store`'s application in the viewer on `port`.
fn send_layout(port: u16, store: &re_sdk::StoreId, blueprint: &Blueprint) -> Result<()> {
    let fail = |what: &str, e: String| Error::Other(format!("viewer on port {port}: {what}: {e}"));
    let rec = re_sdk::RecordingStreamBuilder::new(store.application_id().clone())
        .recording_id(store.recording_id().clone())
        .send_properties(false)
        .connect_grpc_opts(format!("rerun+http://127.0.0.1:{port}/proxy"))
        .map_err(|e| fail("cannot connect", e.to_string()))?;
    blueprint
        .send(
            &rec,
            re_sdk::blueprint::BlueprintActivation {
                make_active: true,
                make_default: false,
            },
        )
        .map_err(|e| fail("cannot send the layout", e.to_string()))?;
    rec.flush_with_timeout(std::time::Duration::from_secs(60))
        .map_err(|e| fail("the layout did not arrive", e.to_string()))?;
    Ok(())
}

fn run_viewer(
    rerun: &Path,
    recordings: &[PathBuf],
    png: &Path,
    more: &[(Blueprint, PathBuf)],
    home: &Path,
) -> Result<()> {
    crate::atomic::create_parent(png)?;
    let python = python_of(rerun)?;
    let store = match (more.is_empty(), recordings) {
        (true, _) => None,
        (false, [one]) => Some(store_of(one)?),
        (false, _) => {
            return Err(Error::Other(
                "more layouts need exactly one recording".into(),
            ));
        }
    };
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map_err(|e| Error::Other(format!("no free local port for the viewer: {e}")))?
        .port();
    let log = home.join("viewer.log");
    let log_file = std::fs::File::create(&log).map_err(|e| Error::io(&log, e))?;
    let env = |c: &mut Command| {
        c.env("XDG_CONFIG_HOME", home.join("config"))
            .env("XDG_DATA_HOME", home.join("data"))
            .env("XDG_CACHE_HOME", home.join("cache"))
            .stdin(Stdio::null());
    };
    let mut viewer = Command::new(rerun);
    viewer
        .args(["--headless", "--hide-welcome-screen", "--port"])
        .arg(port.to_string())
        .arg("--window-size")
        .arg(format!("{}x{}", WINDOW.0, WINDOW.1))
        .args(recordings)
        .stdout(log_file.try_clone().map_err(|e| Error::io(&log, e))?)
        .stderr(log_file);
    // Its own process group, so that dropping `Killed` stops the native viewer too.
    std::os::unix::process::CommandExt::process_group(&mut viewer, 0);
    env(&mut viewer);
    let viewer = Killed(viewer.spawn().map_err(|e| {
        Error::Other(format!(
            "cannot run the Rerun viewer {} ({e}): pip install rerun-sdk==0.36.3, or set RELOCKIT_RERUN",
            rerun.display()
        ))
    })?);
    // One settled picture per layout: the recording's own, then each sent one (which must differ
    // from the picture before it).
    let settle = |png: &Path, before: Option<&Path>, k: usize| -> Result<()> {
        let _ = std::fs::remove_file(png);
        let mut client = Command::new(&python);
        client
            .arg("-c")
            .arg(SETTLE)
            .arg(port.to_string())
            .arg(home.join(format!("shot{k}")))
            .arg(png)
            .arg("300")
            .args(before)
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        env(&mut client);
        let out = client
            .output()
            .map_err(|e| Error::Other(format!("cannot run {} ({e})", python.display())))?;
        if out.status.success() && png.is_file() {
            return Ok(());
        }
        let tail: String = {
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            let lines: Vec<&str> = text.lines().collect();
            lines[lines.len().saturating_sub(15)..].join("\n")
        };
        Err(Error::Other(format!(
            "no screenshot of {} in the Rerun viewer: {}\nthe viewer's last lines:\n{tail}",
            recordings
                .iter()
                .map(|r| r.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            String::from_utf8_lossy(&out.stderr).trim()
        )))
    };
    settle(png, None, 0)?;
    let mut before = png.to_path_buf();
    for (k, (blueprint, shot)) in more.iter().enumerate() {
        crate::atomic::create_parent(shot)?;
        send_layout(port, store.as_ref().expect("one recording"), blueprint)?;
        settle(shot, Some(&before), k + 1)?;
        before = shot.clone();
    }
    drop(viewer);
    Ok(())
}

/// The viewport (the views' area) in a screenshot of a layout from [`Node::blueprint`], as
/// fractions of the window: below the top bar, above the collapsed time panel (measured on
/// rerun 0.36.3 at [`WINDOW`]).
pub const VIEWPORT: Rect = [0.0, 0.03, 1.0, 0.965];

/// One view's verdict in a screenshot.
#[derive(Clone, Debug)]
pub struct ViewCheck {
    pub name: String,
    pub ok: bool,
    /// What was measured, in words.
    pub detail: String,
}

/// Checks every visible view of `layout` in the screenshot `png` against its [`Expect`]: the
/// central part of each view's rectangle (away from its title bar and borders) is measured.
pub fn check_screenshot(png: &Path, layout: &Node) -> Result<Vec<ViewCheck>> {
    let img = image::open(png)
        .map_err(|e| Error::format(png, format!("cannot read the screenshot: {e}")))?
        .into_rgb8();
    let (w, h) = (f64::from(img.width()), f64::from(img.height()));
    let mut out = Vec::new();
    for (view, [x0, y0, x1, y1]) in layout.visible_views(VIEWPORT) {
        let (dx, dy) = (x1 - x0, y1 - y0);
        let (a0, a1) = ((x0 + 0.12 * dx) * w, (x1 - 0.12 * dx) * w);
        let (b0, b1) = ((y0 + 0.2 * dy) * h, (y1 - 0.12 * dy) * h);
        let mut pixels = Vec::new();
        for y in (b0 as u32)..(b1 as u32).min(img.height()) {
            for x in (a0 as u32)..(a1 as u32).min(img.width()) {
                pixels.push(img.get_pixel(x, y).0);
            }
        }
        let n = pixels.len().max(1) as f64;
        let (ok, detail) = match &view.expect {
            Expect::Picture => {
                // The most common colour (quantised) is the background; a picture differs from it.
                let mut counts = std::collections::HashMap::new();
                for p in &pixels {
                    *counts.entry(p.map(|c| c / 16)).or_insert(0usize) += 1;
                }
                let mode = counts.values().copied().max().unwrap_or(0);
                let other = 1.0 - mode as f64 / n;
                (
                    other > 0.25,
                    format!(
                        "{:.0} % of the view differs from its most common colour (> 25 % expected)",
                        other * 100.0
                    ),
                )
            }
            Expect::Colour(rgb, min) => colour_check(&pixels, &[*rgb], *min),
            Expect::AnyColour(rgbs, min) => colour_check(&pixels, rgbs, *min),
        };
        out.push(ViewCheck {
            name: view.name.clone(),
            ok,
            detail,
        });
    }
    Ok(out)
}

/// The fraction of `pixels` within 40 of any of `rgbs` per channel, against `min`.
fn colour_check(pixels: &[[u8; 3]], rgbs: &[[u8; 3]], min: f64) -> (bool, String) {
    let near = |p: &[u8; 3], rgb: &[u8; 3]| {
        p.iter()
            .zip(rgb)
            .all(|(a, b)| (i32::from(*a) - i32::from(*b)).abs() <= 40)
    };
    let fraction = pixels
        .iter()
        .filter(|p| rgbs.iter().any(|rgb| near(p, rgb)))
        .count() as f64
        / pixels.len().max(1) as f64;
    let colours = rgbs
        .iter()
        .map(|c| format!("{c:?}"))
        .collect::<Vec<_>>()
        .join(" or ");
    (
        fraction >= min,
        format!(
            "{:.3} % of the view is drawn in {colours} (>= {:.3} % expected)",
            fraction * 100.0,
            min * 100.0
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(name: &str) -> Node {
        Node::view(name, Kind::Spatial2D, "/", &[], Expect::Picture)
    }

    #[test]
    fn rectangles_follow_the_shares_grids_and_first_tabs() {
        let layout = Node::row(vec![
            (3.0, v("left")),
            (
                1.0,
                Node::column(vec![
                    (1.0, Node::grid(2, vec![v("a"), v("b"), v("c")])),
                    (1.0, Node::tabs(vec![v("shown"), v("hidden")])),
                ]),
            ),
        ]);
        let views = layout.visible_views([0.0, 0.0, 1.0, 1.0]);
        let by_name: std::collections::BTreeMap<&str, Rect> =
            views.iter().map(|(v, r)| (v.name.as_str(), *r)).collect();
        assert_eq!(by_name.len(), 5, "{by_name:?}");
        assert_eq!(by_name["left"], [0.0, 0.0, 0.75, 1.0]);
        assert_eq!(by_name["a"], [0.75, 0.0, 0.875, 0.25]);
        assert_eq!(by_name["b"], [0.875, 0.0, 1.0, 0.25]);
        assert_eq!(by_name["c"], [0.75, 0.25, 0.875, 0.5]);
        assert_eq!(by_name["shown"], [0.75, 0.5, 1.0, 1.0]);
        assert!(!by_name.contains_key("hidden"));
        assert_eq!(layout.all_views().len(), 6);
    }

    #[test]
    fn tab_variants_show_every_hidden_tab_once() {
        let layout = Node::row(vec![
            (1.0, Node::tabs(vec![v("a1"), v("a2"), v("a3")])),
            (
                1.0,
                Node::column(vec![(1.0, Node::tabs(vec![v("b1"), v("b2")]))]),
            ),
        ]);
        let shown = |n: &Node| -> Vec<String> {
            n.visible_views([0.0, 0.0, 1.0, 1.0])
                .iter()
                .map(|(v, _)| v.name.clone())
                .collect()
        };
        assert_eq!(shown(&layout), ["a1", "b1"]);
        let variants: Vec<Vec<String>> = layout.tab_variants().iter().map(shown).collect();
        assert_eq!(variants, [["a2", "b1"], ["a3", "b1"], ["a1", "b2"]]);
        // The other tabs keep their order behind the one brought forward.
        let third = &layout.tab_variants()[1];
        let Node::Container { children, .. } = third else {
            panic!("a row")
        };
        let names: Vec<&str> = children[0]
            .1
            .all_views()
            .iter()
            .map(|v| v.name.as_str())
            .collect();
        assert_eq!(names, ["a3", "a1", "a2"]);
        assert!(v("alone").tab_variants().is_empty());
    }

    #[test]
    fn a_screenshot_check_tells_pictures_and_colours_from_empty_views() {
        // Left half a noisy picture, right half empty background with a thin red and a thin blue
        // line (2 of the 68 rows measured each).
        let (w, h) = (200u32, 100u32);
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            if x < w / 2 {
                let v = ((x * 7 + y * 13) % 256) as u8;
                image::Rgb([v, v, v])
            } else if y == h / 2 || y == h / 2 + 1 {
                image::Rgb([230, 40, 40])
            } else if y == h / 2 + 10 || y == h / 2 + 11 {
                image::Rgb([40, 90, 230])
            } else {
                image::Rgb([20, 20, 24])
            }
        });
        let dir = tempfile::tempdir().expect("tempdir");
        let png = dir.path().join("shot.png");
        img.save(&png).expect("save");
        let layout = |left: Expect, right: Expect| {
            Node::row(vec![
                (1.0, Node::view("left", Kind::Spatial2D, "/", &[], left)),
                (1.0, Node::view("right", Kind::TimeSeries, "/", &[], right)),
            ])
        };
        let checks = check_screenshot(
            &png,
            &layout(Expect::Picture, Expect::Colour([230, 40, 40], 0.01)),
        )
        .expect("check");
        assert!(checks.iter().all(|c| c.ok), "{checks:?}");
        let checks = check_screenshot(
            &png,
            &layout(Expect::Colour([230, 40, 40], 0.01), Expect::Picture),
        )
        .expect("check");
        assert!(checks.iter().all(|c| !c.ok), "{checks:?}");
        // Overlapping series: together the two colours cover what neither does alone.
        let both = Expect::AnyColour(vec![[230, 40, 40], [40, 90, 230]], 0.05);
        let checks = check_screenshot(&png, &layout(Expect::Picture, both)).expect("check");
        assert!(checks.iter().all(|c| c.ok), "{checks:?}");
        for alone in [[230, 40, 40], [40, 90, 230]] {
            let checks =
                check_screenshot(&png, &layout(Expect::Picture, Expect::Colour(alone, 0.05)))
                    .expect("check");
            assert!(!checks[1].ok, "{checks:?}");
        }
    }
}
