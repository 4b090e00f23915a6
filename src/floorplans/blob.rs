//! An object-store-shaped API (put / get / delete / list on '/'-separated
//! keys) with a local-directory implementation. Writes are atomic (temp
//! file, fsync, rename, fsync of the directory), so a crash leaves either
//! the old object or the new one. A bucket-backed store for fleets
//! implements the same trait.

use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

pub trait BlobStore: Send + Sync + 'static {
    fn put(&self, key: &str, bytes: &[u8]) -> io::Result<()>;
    fn get(&self, key: &str) -> io::Result<Option<Vec<u8>>>;
    /// True when something was deleted.
    fn delete(&self, key: &str) -> io::Result<bool>;
    /// Every key under `prefix` (a '/'-terminated folder), in no order.
    fn list(&self, prefix: &str) -> io::Result<Vec<String>>;
}

pub struct LocalDir {
    root: PathBuf,
    counter: AtomicU64,
}

const TMP_MARK: &str = ".tmp-";

impl LocalDir {
    pub fn open(root: &Path) -> io::Result<Self> {
        fs::create_dir_all(root)?;
        Ok(LocalDir { root: root.to_owned(), counter: AtomicU64::new(0) })
    }

    fn path(&self, key: &str) -> io::Result<PathBuf> {
        let ok = !key.is_empty() && key.split('/').all(|p| !p.is_empty() && p != "." && p != ".." && !p.contains('\\'));
        if !ok {
            return Err(io::Error::new(io::ErrorKind::InvalidInput, format!("bad key {key:?}")));
        }
        Ok(self.root.join(key))
    }
}

fn sync_dir(dir: &Path) -> io::Result<()> {
    fs::File::open(dir)?.sync_all()
}

impl BlobStore for LocalDir {
    fn put(&self, key: &str, bytes: &[u8]) -> io::Result<()> {
        let path = self.path(key)?;
        let dir = path.parent().unwrap_or(&self.root).to_owned();
        fs::create_dir_all(&dir)?;
        let n = self.counter.fetch_add(1, Ordering::Relaxed);
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("blob");
        let tmp = dir.join(format!("{name}{TMP_MARK}{}-{n}", std::process::id()));
        let result = (|| {
            let mut file = fs::File::create(&tmp)?;
            file.write_all(bytes)?;
            file.sync_all()?;
            fs::rename(&tmp, &path)?;
            sync_dir(&dir)
        })();
        if result.is_err() {
            let _ = fs::remove_file(&tmp);
        }
        result
    }

    fn get(&self, key: &str) -> io::Result<Option<Vec<u8>>> {
        match fs::read(self.path(key)?) {
            Ok(bytes) => Ok(Some(bytes)),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }

    fn delete(&self, key: &str) -> io::Result<bool> {
        let path = self.path(key)?;
        match fs::remove_file(&path) {
            Ok(()) => {
                if let Some(dir) = path.parent() {
                    sync_dir(dir)?;
                }
                Ok(true)
            }
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(false),
            Err(e) => Err(e),
        }
    }

    fn list(&self, prefix: &str) -> io::Result<Vec<String>> {
        let mut out = Vec::new();
        let start = self.root.join(prefix.trim_end_matches('/'));
        let mut stack = vec![start];
        while let Some(dir) = stack.pop() {
            let entries = match fs::read_dir(&dir) {
                Ok(e) => e,
                Err(e) if e.kind() == io::ErrorKind::NotFound => continue,
                Err(e) => return Err(e),
            };
            for entry in entries {
                let entry = entry?;
                let path = entry.path();
                if entry.file_type()?.is_dir() {
                    stack.push(path);
                    continue;
                }
                let Ok(rel) = path.strip_prefix(&self.root) else { continue };
                let key = rel.to_string_lossy().replace('\\', "/");
                // A temp file is a write that did not finish: not an object.
                if !key.contains(TMP_MARK) {
                    out.push(key);
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn put_get_list_delete_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let store = LocalDir::open(dir.path()).unwrap();
        store.put("a/b/c.json", b"one").unwrap();
        store.put("a/b/c.json", b"two").unwrap();
        store.put("a/d", b"x").unwrap();
        assert_eq!(store.get("a/b/c.json").unwrap().as_deref(), Some(&b"two"[..]));
        assert_eq!(store.get("a/zz").unwrap(), None);
        let mut keys = store.list("a/").unwrap();
        keys.sort();
        assert_eq!(keys, ["a/b/c.json", "a/d"]);
        assert!(store.delete("a/d").unwrap());
        assert!(!store.delete("a/d").unwrap());
        assert_eq!(store.list("nothing/").unwrap(), Vec::<String>::new());
    }

    #[test]
    fn leftover_temp_files_are_not_objects_and_keys_cannot_escape() {
        let dir = tempfile::tempdir().unwrap();
        let store = LocalDir::open(dir.path()).unwrap();
        std::fs::create_dir_all(dir.path().join("a")).unwrap();
        std::fs::write(dir.path().join("a/x.tmp-1-2"), b"half").unwrap();
        assert!(store.list("a/").unwrap().is_empty());
        for bad in ["../x", "a//b", "", "a/./b", "/abs"] {
            assert!(store.put(bad, b"").is_err(), "{bad}");
        }
    }
}
