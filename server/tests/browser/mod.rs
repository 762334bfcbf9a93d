//! A headless Chromium driven over the DevTools protocol on a pipe (`--remote-debugging-pipe`:
//! JSON messages ended by a NUL byte, commands written to the browser's fd 3, replies read
//! from its fd 4). Just enough to open a page, wait until a condition on it holds, read its DOM
//! and take a screenshot.
//!
//! Why not the one-shot `chromium --dump-dom --virtual-time-budget=...`: virtual time stands
//! still while a request is open, and a page that follows server-sent events keeps its
//! requests open, so the dump never comes.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use base64::Engine;
use serde_json::{Value, json};
use tempfile::TempDir;
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::process::{Child, ChildStdin, ChildStdout, Command};

/// How long a page may take to get where a test waits for it.
const WAIT: Duration = Duration::from_secs(20);

/// One browser showing one page; killed on drop.
pub struct Browser {
    _child: Child,
    commands: ChildStdin,
    replies: BufReader<ChildStdout>,
    session: String,
    last_id: u64,
    _profile: TempDir,
}

impl Browser {
    /// Starts Chromium (`$CHROMIUM`, default `/usr/bin/chromium`) with a fresh profile and a
    /// 1280x1600 window, and opens `url`. Fails, never skips, when Chromium is missing.
    pub async fn open(url: &str) -> Browser {
        let binary = std::env::var_os("CHROMIUM")
            .map_or_else(|| PathBuf::from("/usr/bin/chromium"), PathBuf::from);
        assert!(
            binary.exists(),
            "{} not found: run .ci/browser.sh to install Chromium (or set $CHROMIUM)",
            binary.display()
        );
        let profile = tempfile::tempdir().unwrap();
        // The shell hands our stdin and stdout to Chromium as fds 3 and 4, the pipe's ends.
        let mut child = Command::new("sh")
            .arg("-c")
            .arg(r#"exec "$0" "$@" 3<&0 4>&1 0</dev/null 1>/dev/null"#)
            .arg(&binary)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--hide-scrollbars",
                "--window-size=1280,1600",
                "--remote-debugging-pipe",
            ])
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .expect("starting chromium");
        let mut browser = Browser {
            commands: child.stdin.take().unwrap(),
            replies: BufReader::new(child.stdout.take().unwrap()),
            _child: child,
            session: String::new(),
            last_id: 0,
            _profile: profile,
        };
        let target = browser.call("Target.createTarget", json!({ "url": "about:blank" })).await;
        let attached = browser
            .call(
                "Target.attachToTarget",
                json!({ "targetId": target["targetId"], "flatten": true }),
            )
            .await;
        browser.session = attached["sessionId"].as_str().unwrap().to_owned();
        let navigated = browser.call("Page.navigate", json!({ "url": url })).await;
        assert!(navigated.get("errorText").is_none(), "opening {url}: {navigated}");
        // Until the new document has loaded, a script could run in about:blank and be cut off.
        let loaded =
            format!("document.URL === {} && document.readyState === 'complete'", json!(url));
        browser.wait_for(&loaded).await;
        browser
    }

    /// Waits until the JS expression `condition` is true on the page, then returns the DOM
    /// as HTML. Panics with the DOM if it does not get there in time.
    pub async fn wait_for(&mut self, condition: &str) -> String {
        let poll = format!(
            "new Promise((resolve, reject) => {{
                const deadline = Date.now() + {ms};
                const poll = () => {{
                    let ok = false;
                    try {{ ok = Boolean({condition}); }} catch (_) {{}}
                    if (ok) resolve(document.documentElement.outerHTML);
                    else if (Date.now() > deadline) reject(new Error('timed out'));
                    else setTimeout(poll, 20);
                }};
                poll();
            }})",
            ms = WAIT.as_millis()
        );
        let result = self.evaluate(&poll).await;
        match result["result"]["value"].as_str() {
            Some(dom) => dom.to_owned(),
            None => {
                let dom = self.evaluate("document.documentElement.outerHTML").await;
                panic!("page never got to `{condition}`: {result}\n{}", dom["result"]["value"])
            }
        }
    }

    /// Runs a script on the page, as a user's action would.
    pub async fn run(&mut self, script: &str) {
        let result = self.evaluate(script).await;
        assert!(result.get("exceptionDetails").is_none(), "{script}: {result}");
    }

    /// Saves a PNG of the window.
    pub async fn screenshot(&mut self, path: &Path) {
        let shot = self.call("Page.captureScreenshot", json!({ "format": "png" })).await;
        let png = base64::engine::general_purpose::STANDARD
            .decode(shot["data"].as_str().unwrap())
            .unwrap();
        std::fs::write(path, png).unwrap();
    }

    async fn evaluate(&mut self, expression: &str) -> Value {
        let params =
            json!({ "expression": expression, "awaitPromise": true, "returnByValue": true });
        self.call("Runtime.evaluate", params).await
    }

    /// Sends one command (to the page once attached) and returns its result; events that
    /// arrive meanwhile are dropped.
    async fn call(&mut self, method: &str, params: Value) -> Value {
        self.last_id += 1;
        let id = self.last_id;
        let mut command = json!({ "id": id, "method": method, "params": params });
        if !self.session.is_empty() {
            command["sessionId"] = json!(self.session);
        }
        let mut bytes = serde_json::to_vec(&command).unwrap();
        bytes.push(0);
        self.commands.write_all(&bytes).await.unwrap();
        let read_reply = async {
            loop {
                let mut message = Vec::new();
                let n = self.replies.read_until(0, &mut message).await.unwrap();
                assert!(n > 0, "chromium closed the DevTools pipe");
                message.pop();
                let reply: Value = serde_json::from_slice(&message).unwrap();
                if reply["id"] == id {
                    return reply;
                }
            }
        };
        let reply = tokio::time::timeout(WAIT + Duration::from_secs(10), read_reply)
            .await
            .unwrap_or_else(|_| panic!("chromium did not answer {method}"));
        assert!(reply.get("error").is_none(), "{method}: {reply}");
        reply["result"].clone()
    }
}
