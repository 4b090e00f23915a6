use super::*;
use crate::floorplans::LocalDir;

fn record(building: &str, floor: &str, etag: &str) -> Record {
    Record {
        building_id: building.into(),
        floor_id: floor.into(),
        pixels_per_meter: 20.0,
        world_transform: None,
        width: 10,
        height: 5,
        etag: etag.into(),
        format: "png".into(),
        image_bytes: 3,
        updated_unix_ms: 1,
    }
}

fn key(b: &str, f: &str) -> FloorplanKey {
    FloorplanKey::new("t", b, f).unwrap()
}

fn open(dir: &std::path::Path) -> Registry {
    Registry::open(Arc::new(LocalDir::open(dir).unwrap())).unwrap()
}

#[test]
fn survives_reopen_and_replaces_old_versions() {
    let dir = tempfile::tempdir().unwrap();
    let reg = open(dir.path());
    assert!(reg.put(&key("b", "1"), record("b", "1", "e1"), b"img").unwrap());
    let tokens = Tokens::new(2, 3, vec![1.0, 2.0, 3.0, 4.0, 5.0, -6.5]);
    reg.save_tokens(&key("b", "1"), "e1", "m@1", &tokens).unwrap();
    assert!(!reg.put(&key("b", "1"), record("b", "1", "e2"), b"img2").unwrap());
    // The replaced version's image and tokens are gone.
    assert_eq!(reg.load_tokens(&key("b", "1"), "e1", "m@1").unwrap(), None);
    reg.save_tokens(&key("b", "1"), "e2", "m@1", &tokens).unwrap();

    let reg = open(dir.path());
    let rec = reg.get(&key("b", "1")).unwrap();
    assert_eq!(rec.etag, "e2");
    assert_eq!(reg.image(&key("b", "1"), &rec).unwrap().as_deref(), Some(&b"img2"[..]));
    assert_eq!(reg.load_tokens(&key("b", "1"), "e2", "m@1").unwrap(), Some(tokens));
    assert_eq!(reg.load_tokens(&key("b", "1"), "e2", "other@1").unwrap(), None);

    assert!(reg.delete(&key("b", "1")).unwrap().is_some());
    assert!(reg.delete(&key("b", "1")).unwrap().is_none());
    assert!(open(dir.path()).is_empty());
    let store = LocalDir::open(dir.path()).unwrap();
    assert!(store.list("floorplans/").unwrap().is_empty());
}

#[test]
fn lists_in_pages_per_tenant_and_building() {
    let dir = tempfile::tempdir().unwrap();
    let reg = open(dir.path());
    for (b, f) in [("a", "1"), ("a", "2"), ("b", "1"), ("c", "9")] {
        reg.put(&key(b, f), record(b, f, "e"), b"x").unwrap();
    }
    let other = FloorplanKey::new("u", "a", "3").unwrap();
    reg.put(&other, record("a", "3", "e"), b"x").unwrap();

    let (page, more) = reg.list("t", None, None, 3);
    assert!(more);
    let names: Vec<_> = page.iter().map(|r| (r.building_id.as_str(), r.floor_id.as_str())).collect();
    assert_eq!(names, [("a", "1"), ("a", "2"), ("b", "1")]);
    let (page, more) = reg.list("t", None, Some(("b", "1")), 3);
    assert!(!more);
    assert_eq!(page.len(), 1);
    let (page, more) = reg.list("t", Some("a"), None, 10);
    assert_eq!((page.len(), more), (2, false));
    let (page, _) = reg.list("u", None, None, 10);
    assert_eq!(page.len(), 1);
}

#[test]
fn corrupt_token_files_are_reported() {
    assert!(decode_tokens(b"nope").is_err());
    let mut bytes = encode_tokens(&Tokens::new(1, 2, vec![1.0, 2.0]));
    bytes.pop();
    assert!(decode_tokens(&bytes).unwrap_err().contains("need"));
}

#[test]
fn refresh_sees_what_another_process_wrote() {
    let dir = tempfile::tempdir().unwrap();
    let ours = open(dir.path());
    let theirs = open(dir.path());
    theirs.put(&key("b", "9"), record("b", "9", "e"), b"x").unwrap();
    assert!(ours.get(&key("b", "9")).is_none());
    assert_eq!(ours.refresh().unwrap(), 1);
    assert_eq!(ours.get(&key("b", "9")).unwrap().etag, "e");
}
