//! What a prepared LIBERO file records about its scene, from the HDF5 `data` group's
//! attributes that the converter keeps (metadata `hdf5.data_attrs`): the JSON of
//! `env_args`, the objects whose poses `obs/object_poses` holds (our generator's
//! `env_args.object_poses.objects`), and the task's target object (the first object of
//! the BDDL goal's first predicate).

use anyhow::{bail, Context};

use crate::format::attrs::Attr;
use crate::format::meta;
use crate::format::reader::PreparedFile;

/// Every movable object's pose per step (our generator's one key beyond LIBERO's layout).
pub const OBJECT_POSES: &str = "obs/object_poses";
/// Values per object in `obs/object_poses`: position xyz, quaternion wxyz.
pub const POSE_VALUES: usize = 7;

/// A string attribute of the source's `data` group; None when the file has none.
pub fn data_attr(file: &PreparedFile, key: &str) -> anyhow::Result<Option<String>> {
    let Some(attrs) = file.metadata(meta::HDF5_DATA_ATTRS) else {
        return Ok(None);
    };
    let Some(raw) = attrs.get(key) else {
        return Ok(None);
    };
    let attr: Attr = serde_json::from_str(raw)
        .map_err(|e| anyhow::anyhow!("metadata `{}` key {key}: {e}", meta::HDF5_DATA_ATTRS))?;
    match attr.as_str() {
        Some(s) => Ok(Some(s.to_string())),
        None => bail!("data@{key} is not a string"),
    }
}

/// `data@env_args` parsed; None when the file has none.
pub fn env_args(file: &PreparedFile) -> anyhow::Result<Option<serde_json::Value>> {
    match data_attr(file, "env_args")? {
        None => Ok(None),
        Some(s) => Ok(Some(serde_json::from_str(&s).map_err(|e| anyhow::anyhow!("data@env_args is not JSON: {e}"))?)),
    }
}

/// The object names of `obs/object_poses`, in its order.
pub fn pose_objects(file: &PreparedFile) -> anyhow::Result<Vec<String>> {
    let args = env_args(file)?.context("no data@env_args (the objects of obs/object_poses are named there)")?;
    let list = args
        .pointer("/object_poses/objects")
        .and_then(|v| v.as_array())
        .context("data@env_args has no object_poses.objects list")?;
    list.iter()
        .map(|v| v.as_str().map(str::to_string).context("data@env_args object_poses.objects holds a non-string"))
        .collect()
}

/// The task's target object: the first argument of the first predicate of the BDDL
/// goal (`(:goal (And (In alphabet_soup_1 basket_1_contain_region)))` → `alphabet_soup_1`).
pub fn goal_object(file: &PreparedFile) -> anyhow::Result<String> {
    let bddl = data_attr(file, "bddl_file_content")?.context("no data@bddl_file_content")?;
    goal_object_of(&bddl).context("data@bddl_file_content: no (:goal ...) with an object predicate")
}

fn goal_object_of(bddl: &str) -> Option<String> {
    let goal = &bddl[bddl.find("(:goal")? + "(:goal".len()..];
    // the innermost first predicate: skip `(And` / `(Or` / `(Not` wrappers
    let mut rest = goal;
    loop {
        let open = rest.find('(')?;
        rest = &rest[open + 1..];
        let mut words = rest.split(|c: char| c.is_whitespace() || c == '(' || c == ')').filter(|w| !w.is_empty());
        let head = words.next()?;
        if ["and", "or", "not"].contains(&head.to_ascii_lowercase().as_str()) {
            continue;
        }
        return words.next().map(str::to_string);
    }
}

#[cfg(test)]
mod tests {
    use super::goal_object_of;

    #[test]
    fn goal_object_skips_connectives() {
        let b = "(define (problem x)\n (:init (On a b))\n (:goal\n  (And (In alphabet_soup_1 basket_1_contain_region))\n )\n)";
        assert_eq!(goal_object_of(b).as_deref(), Some("alphabet_soup_1"));
        assert_eq!(goal_object_of("(:goal (On bowl_1 plate_1))").as_deref(), Some("bowl_1"));
        assert_eq!(goal_object_of("(:init (On a b))"), None);
    }
}
