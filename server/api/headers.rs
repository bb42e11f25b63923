//! Security headers on every response, API and console (finding 8 of issue 21):
//! a Content-Security-Policy the viewer works under, `frame-ancestors 'none'` with
//! `X-Frame-Options: DENY`, `X-Content-Type-Options: nosniff`, `Referrer-Policy: no-referrer`,
//! and `Cache-Control: no-store` on `/api`. (`Strict-Transport-Security` is added by the
//! connection layer, `crate::net`, when it serves TLS.)
//!
//! The viewer (`static/`, built from `web/`) is module scripts and a stylesheet from this
//! server, three.js in the bundle, `fetch` and the WebSocket stream to this server, images
//! `data:`/`blob:`, and inline `style` attributes in the HTML it builds; so: scripts from
//! `'self'` only, styles `'self' 'unsafe-inline'`, `connect-src 'self'` with `ws:`/`wss:` of
//! the request's own host (older browsers do not count WebSockets as `'self'`). The docs page
//! (`/api/v1/docs`, `docs.html`) has one inline script, allowed by its SHA-256 and nothing else.

use std::sync::OnceLock;

use axum::extract::Request;
use axum::http::{HeaderMap, HeaderValue, header};
use axum::middleware::Next;
use axum::response::Response;
use sha2::{Digest, Sha256};

/// The policy of everything but the docs page; `{connect}` is filled per request.
const CSP_BASE: &str = "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; \
     img-src 'self' data: blob:; font-src 'self'; object-src 'none'; base-uri 'none'; \
     form-action 'self'; frame-ancestors 'none'";

/// Adds the security headers to every response (see the module's rules).
pub async fn security_headers(request: Request, next: Next) -> Response {
    let path = request.uri().path();
    let is_api = path == "/api" || path.starts_with("/api/");
    let is_docs = path == "/api/v1/docs";
    let host = request
        .headers()
        .get(header::HOST)
        .and_then(|h| h.to_str().ok())
        .filter(|h| is_plain_host(h))
        .map(str::to_string);
    let mut response = next.run(request).await;
    let csp = if is_docs {
        docs_policy().to_string()
    } else {
        let connect = match &host {
            Some(h) => format!("connect-src 'self' ws://{h} wss://{h}"),
            None => "connect-src 'self'".to_string(),
        };
        format!("{CSP_BASE}; {connect}")
    };
    let headers = response.headers_mut();
    if let Ok(value) = HeaderValue::from_str(&csp) {
        headers.insert(header::CONTENT_SECURITY_POLICY, value);
    }
    set(headers, header::X_FRAME_OPTIONS, "DENY");
    set(headers, header::X_CONTENT_TYPE_OPTIONS, "nosniff");
    set(headers, header::REFERRER_POLICY, "no-referrer");
    if is_api {
        set(headers, header::CACHE_CONTROL, "no-store");
    }
    response
}

fn set(headers: &mut HeaderMap, name: header::HeaderName, value: &'static str) {
    headers.insert(name, HeaderValue::from_static(value));
}

/// A `Host` that can go into a CSP source as it is: a name or address and a port, nothing
/// that could add another source or directive.
fn is_plain_host(host: &str) -> bool {
    !host.is_empty()
        && host.len() <= 255
        && host
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b".-:[]".contains(&b))
}

/// The docs page's policy: its inline script by hash, its inline `<style>`, `fetch` of
/// `openapi.json` from this server.
fn docs_policy() -> &'static str {
    static POLICY: OnceLock<String> = OnceLock::new();
    POLICY.get_or_init(|| {
        let hashes: Vec<String> = inline_scripts(include_str!("docs.html"))
            .map(|script| {
                let digest = Sha256::digest(script.as_bytes());
                format!("'sha256-{}'", base64_encode(&digest))
            })
            .collect();
        format!(
            "default-src 'self'; script-src {}; style-src 'self' 'unsafe-inline'; \
             img-src 'self' data:; connect-src 'self'; object-src 'none'; base-uri 'none'; \
             form-action 'none'; frame-ancestors 'none'",
            if hashes.is_empty() {
                "'none'".to_string()
            } else {
                hashes.join(" ")
            }
        )
    })
}

/// The bodies of the `<script>` elements without attributes in `html`, exactly as a browser
/// hashes them (between `<script>` and `</script>`).
fn inline_scripts(html: &str) -> impl Iterator<Item = &str> {
    html.split("<script>")
        .skip(1)
        .filter_map(|rest| rest.split_once("</script>").map(|(body, _)| body))
}

/// Standard base64 with padding (CSP hash sources).
fn base64_encode(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            chunk.get(1).copied().unwrap_or(0),
            chunk.get(2).copied().unwrap_or(0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(ALPHABET[((n >> (18 - 6 * i)) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_the_rfc_4648_vectors() {
        for (input, expected) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64_encode(input.as_bytes()), expected, "{input:?}");
        }
    }

    #[test]
    fn the_docs_page_has_one_inline_script_and_the_policy_names_its_hash() {
        let scripts: Vec<&str> = inline_scripts(include_str!("docs.html")).collect();
        assert_eq!(scripts.len(), 1, "docs.html's inline scripts changed");
        assert!(scripts[0].contains("openapi.json"));
        let policy = docs_policy();
        assert!(policy.contains("script-src 'sha256-"), "{policy}");
        assert!(!policy.contains("unsafe-eval"), "{policy}");
    }

    #[test]
    fn hosts_that_could_widen_the_policy_are_left_out() {
        assert!(is_plain_host("127.0.0.1:8080"));
        assert!(is_plain_host("[::1]:8080"));
        assert!(is_plain_host("plant-console.example"));
        assert!(!is_plain_host("a.example *"));
        assert!(!is_plain_host("a.example; script-src *"));
        assert!(!is_plain_host(""));
    }
}
