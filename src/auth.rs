//! Bearer-token authentication. Each token names a tenant (floorplans are
//! per tenant) and a role. Tokens are compared by their sha256, so the
//! lookup's timing says nothing about how much of a guess was right.

use std::collections::HashMap;
use std::path::Path;

use sha2::{Digest, Sha256};

use crate::floorplans::{check_id, DEFAULT_TENANT};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Localize, get and list floorplans.
    Client,
    /// Also put and delete floorplans.
    Admin,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Principal {
    pub tenant: String,
    pub role: Role,
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum AuthError {
    #[error("missing credentials: send the header `authorization: Bearer <token>`")]
    Missing,
    #[error("the bearer token is not valid")]
    Invalid,
    #[error("this token may not {0}: it needs the admin role")]
    Forbidden(&'static str),
}

pub enum Auth {
    /// Every caller is admin of the default tenant.
    Open,
    Tokens(HashMap<[u8; 32], Principal>),
}

impl std::fmt::Debug for Auth {
    // Never prints token digests.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Auth::Open => f.write_str("Auth::Open"),
            Auth::Tokens(t) => write!(f, "Auth::Tokens({} tokens)", t.len()),
        }
    }
}

fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

impl Auth {
    pub fn load(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::parse(&text).map_err(|e| format!("{}: {e}", path.display()))
    }

    pub fn parse(text: &str) -> Result<Self, String> {
        let mut tokens = HashMap::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let fields: Vec<&str> = line.split_whitespace().collect();
            let [token, tenant, role] = fields[..] else {
                return Err(format!("line {}: expected `<token> <tenant> <admin|client>`", n + 1));
            };
            check_id("tenant", tenant).map_err(|e| format!("line {}: {e}", n + 1))?;
            let role = match role {
                "admin" => Role::Admin,
                "client" => Role::Client,
                other => return Err(format!("line {}: role {other:?} is not admin or client", n + 1)),
            };
            if token.len() < 16 {
                return Err(format!("line {}: tokens must be at least 16 characters", n + 1));
            }
            tokens.insert(digest(token), Principal { tenant: tenant.into(), role });
        }
        Ok(Auth::Tokens(tokens))
    }

    /// `authorization` is the header's value, if any; `action` names what
    /// an admin-only call does, `None` for calls any role may make.
    pub fn check(&self, authorization: Option<&str>, action: Option<&'static str>) -> Result<Principal, AuthError> {
        let principal = match self {
            Auth::Open => return Ok(Principal { tenant: DEFAULT_TENANT.into(), role: Role::Admin }),
            Auth::Tokens(tokens) => {
                let value = authorization.ok_or(AuthError::Missing)?;
                let token = value
                    .strip_prefix("Bearer ")
                    .or_else(|| value.strip_prefix("bearer "))
                    .ok_or(AuthError::Missing)?
                    .trim();
                tokens.get(&digest(token)).cloned().ok_or(AuthError::Invalid)?
            }
        };
        match (action, principal.role) {
            (Some(what), Role::Client) => Err(AuthError::Forbidden(what)),
            _ => Ok(principal),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILE: &str = "# comment\nadmin-token-0123456789 acme admin\nclient-token-0123456789 acme client\n";

    #[test]
    fn roles_and_tenants_come_from_the_file() {
        let auth = Auth::parse(FILE).unwrap();
        let p = auth.check(Some("Bearer admin-token-0123456789"), Some("put floorplans")).unwrap();
        assert_eq!(p, Principal { tenant: "acme".into(), role: Role::Admin });
        assert!(auth.check(Some("Bearer client-token-0123456789"), None).is_ok());
        assert_eq!(
            auth.check(Some("Bearer client-token-0123456789"), Some("put floorplans")),
            Err(AuthError::Forbidden("put floorplans"))
        );
        assert_eq!(auth.check(None, None), Err(AuthError::Missing));
        assert_eq!(auth.check(Some("Basic abc"), None), Err(AuthError::Missing));
        assert_eq!(auth.check(Some("Bearer nope-nope-nope-nope"), None), Err(AuthError::Invalid));
    }

    #[test]
    fn bad_files_say_which_line() {
        assert!(Auth::parse("short acme admin").unwrap_err().contains("line 1"));
        assert!(Auth::parse("x\n").unwrap_err().contains("line 1"));
        assert!(Auth::parse("0123456789abcdef acme root").unwrap_err().contains("root"));
        assert_eq!(Auth::Open.check(None, Some("x")).unwrap().tenant, "default");
    }
}
