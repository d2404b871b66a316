//! Parameter checkpoints as safetensors files (f32, little-endian), one tensor per parameter
//! under its PyTorch-style name, so `safetensors.torch.load_file` reads them directly.

use std::path::Path;

use anyhow::{Context, bail, ensure};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use super::params::ParamStore;

/// Serialises every parameter of `store` to safetensors bytes.
pub fn to_bytes(store: &ParamStore) -> anyhow::Result<Vec<u8>> {
    to_bytes_with_metadata(store, [])
}

/// [`to_bytes`] with string metadata in the safetensors header.
pub fn to_bytes_with_metadata(
    store: &ParamStore,
    metadata: impl IntoIterator<Item = (String, String)>,
) -> anyhow::Result<Vec<u8>> {
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = store
        .iter()
        .map(|(_, p)| {
            let data = p.value.iter().flat_map(|x| x.to_le_bytes()).collect();
            (p.name.clone(), p.shape.dims().to_vec(), data)
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(n, s, d)| Ok((n.as_str(), TensorView::new(Dtype::F32, s.clone(), d)?)))
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
    let metadata: std::collections::HashMap<String, String> = metadata.into_iter().collect();
    let metadata = (!metadata.is_empty()).then_some(metadata);
    Ok(safetensors::serialize(views, metadata)?)
}

/// Tensors by name, and the header's string metadata.
pub type TensorsAndMetadata = (
    std::collections::HashMap<String, Vec<f32>>,
    std::collections::HashMap<String, String>,
);

/// Every f32 tensor of safetensors bytes by name, and the header metadata.
pub fn read_all(bytes: &[u8]) -> anyhow::Result<TensorsAndMetadata> {
    let (_, header) = SafeTensors::read_metadata(bytes)?;
    let st = SafeTensors::deserialize(bytes)?;
    let mut out = std::collections::HashMap::new();
    for (name, view) in st.tensors() {
        ensure!(
            view.dtype() == Dtype::F32,
            "`{name}`: dtype {:?}, expected F32",
            view.dtype()
        );
        let values = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        out.insert(name, values);
    }
    Ok((out, header.metadata().clone().unwrap_or_default()))
}

/// Overwrites every parameter of `store` from safetensors bytes; the names, shapes and dtype must
/// match exactly (a missing or extra tensor is an error that names it), and every value must be
/// finite.
pub fn from_bytes(store: &mut ParamStore, bytes: &[u8]) -> anyhow::Result<()> {
    let st = SafeTensors::deserialize(bytes)?;
    for name in st.names() {
        store
            .id(name)
            .with_context(|| format!("checkpoint tensor `{name}` has no parameter"))?;
    }
    let ids: Vec<_> = store.iter().map(|(id, _)| id).collect();
    for id in ids {
        let p = store.get(id);
        let name = p.name.clone();
        let view = st
            .tensor(&name)
            .with_context(|| format!("checkpoint lacks parameter `{name}`"))?;
        ensure!(
            view.dtype() == Dtype::F32,
            "`{name}`: dtype {:?}, expected F32",
            view.dtype()
        );
        if view.shape() != p.shape.dims() {
            bail!(
                "`{name}`: checkpoint shape {:?}, parameter shape {:?}",
                view.shape(),
                p.shape
            );
        }
        let dst = store.value_mut(id);
        for (d, c) in dst.iter_mut().zip(view.data().chunks_exact(4)) {
            *d = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        }
        // Weights are finite by construction (a diverging fit stops before it saves), so a
        // non-finite one is damage, refused here rather than met later as a "divergence".
        if let Some(at) = dst.iter().position(|v| !v.is_finite()) {
            bail!(
                "`{name}` holds a non-finite value ({} at element {at})",
                dst[at]
            );
        }
    }
    Ok(())
}

/// Writes `store` to a safetensors file.
pub fn save(store: &ParamStore, path: &Path) -> anyhow::Result<()> {
    let bytes = to_bytes(store)?;
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Loads a safetensors file into `store` (see [`from_bytes`]).
pub fn load(store: &mut ParamStore, path: &Path) -> anyhow::Result<()> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    from_bytes(store, &bytes).with_context(|| format!("loading {}", path.display()))
}
