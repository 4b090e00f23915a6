//! Where the load may go: this machine only. A load generator pointed at
//! someone else's host is an attack, so anything that is not loopback
//! (127.0.0.0/8, ::1, localhost resolving to loopback) is refused before a
//! single byte is sent.

use std::net::{IpAddr, SocketAddr, ToSocketAddrs};

use http::Uri;

/// A checked target: what the user typed and the loopback socket address the
/// connection really goes to (a name is resolved once, here, so a later
/// lookup cannot send the traffic elsewhere).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Target {
    pub shown: String,
    pub addr: SocketAddr,
}

impl Target {
    pub fn endpoint_uri(&self) -> String {
        format!("http://{}", self.addr)
    }
}

/// True for a literal loopback address or the name localhost. Brackets of an
/// IPv6 URI host are accepted.
pub fn is_loopback_host(host: &str) -> bool {
    let h = host.strip_prefix('[').and_then(|h| h.strip_suffix(']')).unwrap_or(host);
    if h.eq_ignore_ascii_case("localhost") || h.eq_ignore_ascii_case("localhost.") {
        return true;
    }
    match h.parse::<IpAddr>() {
        Ok(ip) => is_loopback_ip(ip),
        Err(_) => false,
    }
}

pub fn is_loopback_ip(ip: IpAddr) -> bool {
    match ip {
        IpAddr::V4(a) => a.is_loopback(),
        IpAddr::V6(a) => a.is_loopback() || a.to_ipv4_mapped().is_some_and(|v4| v4.is_loopback()),
    }
}

/// Parses `--target` and checks its form: `http://HOST[:PORT]` with a
/// loopback HOST, no path. Does not resolve names (see [`resolve`]).
pub fn parse(target: &str) -> Result<(String, u16), String> {
    let uri: Uri = target
        .parse()
        .map_err(|e| format!("--target {target:?} is not a URI ({e}); write e.g. http://127.0.0.1:50051"))?;
    match uri.scheme_str() {
        Some("http") => {}
        Some(other) => {
            return Err(format!("--target scheme {other:?}: only http:// is supported (plaintext on loopback)"))
        }
        None => return Err(format!("--target {target:?} needs a scheme: http://127.0.0.1:50051")),
    }
    let host = uri.host().ok_or_else(|| format!("--target {target:?} has no host"))?;
    if !is_loopback_host(host) {
        return Err(format!(
            "--target host {host:?} is not loopback: the load generator only sends to this machine \
             (127.0.0.0/8, ::1 or localhost)"
        ));
    }
    if !matches!(uri.path(), "" | "/") || uri.query().is_some() {
        return Err(format!("--target {target:?}: no path or query, just http://HOST:PORT"));
    }
    let host = host.strip_prefix('[').and_then(|h| h.strip_suffix(']')).unwrap_or(host);
    Ok((host.to_owned(), uri.port_u16().unwrap_or(80)))
}

/// Resolves a parsed target and insists that every address it names is
/// loopback (a tampered hosts file must not turn `localhost` into a remote
/// host).
pub fn resolve(target: &str) -> Result<Target, String> {
    let (host, port) = parse(target)?;
    let addrs: Vec<SocketAddr> = (host.as_str(), port)
        .to_socket_addrs()
        .map_err(|e| format!("--target {target:?}: cannot resolve {host:?}: {e}"))?
        .collect();
    if addrs.is_empty() {
        return Err(format!("--target {target:?}: {host:?} resolves to nothing"));
    }
    if let Some(bad) = addrs.iter().find(|a| !is_loopback_ip(a.ip())) {
        return Err(format!("--target {target:?}: {host:?} resolves to {bad}, which is not loopback"));
    }
    // Prefer IPv4: servers bind 127.0.0.1 by default.
    let addr = addrs.iter().find(|a| a.is_ipv4()).copied().unwrap_or(addrs[0]);
    Ok(Target { shown: target.to_owned(), addr })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loopback_hosts_pass() {
        for h in ["127.0.0.1", "127.255.3.4", "::1", "[::1]", "localhost", "LocalHost", "::ffff:127.0.0.9"] {
            assert!(is_loopback_host(h), "{h}");
        }
    }

    #[test]
    fn other_hosts_are_refused() {
        for h in [
            "10.0.0.1",
            "192.168.1.10",
            "172.16.0.1",
            "0.0.0.0",
            "128.0.0.1",
            "8.8.8.8",
            "::",
            "::2",
            "[fe80::1]",
            "::ffff:10.0.0.1",
            "example.com",
            "localhost.example.com",
            "127.0.0.1.nip.io",
            "",
        ] {
            assert!(!is_loopback_host(h), "{h}");
        }
    }

    #[test]
    fn parse_checks_scheme_host_and_path() {
        assert_eq!(parse("http://127.0.0.1:50051").unwrap(), ("127.0.0.1".into(), 50051));
        assert_eq!(parse("http://[::1]:7000/").unwrap(), ("::1".into(), 7000));
        assert_eq!(parse("http://localhost").unwrap(), ("localhost".into(), 80));
        assert!(parse("https://127.0.0.1:50051").unwrap_err().contains("only http://"));
        assert!(parse("127.0.0.1:50051").is_err());
        assert!(parse("http://10.1.2.3:50051").unwrap_err().contains("not loopback"));
        assert!(parse("http://example.com:50051").unwrap_err().contains("not loopback"));
        assert!(parse("http://127.0.0.1:50051/floorloc").unwrap_err().contains("no path"));
        assert!(parse("not a uri at all").is_err());
    }

    #[test]
    fn resolve_gives_a_loopback_socket() {
        let t = resolve("http://127.0.0.1:50051").unwrap();
        assert_eq!(t.addr, "127.0.0.1:50051".parse().unwrap());
        assert_eq!(t.endpoint_uri(), "http://127.0.0.1:50051");
        let t = resolve("http://localhost:9").unwrap();
        assert!(t.addr.ip().is_loopback());
    }
}
