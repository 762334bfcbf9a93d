//! Inference for one scene: BatchNorm folded into the convs, plain tensors (no variables,
//! so candle records no backward graph), optionally at reduced precision.

use candle_core::{DType, Tensor};

use crate::Error;
use crate::net::block::ConvBn;
use crate::net::config::NetConfig;
use crate::net::conv::conv2d;
use crate::net::head::sigma_from_logit;
use crate::net::model::{MultiSceneNet, Prediction};
use crate::net::params::{Key, ParamStore};

/// A conv with bias, BN folded in: y = conv(x, w * scale) + shift.
#[derive(Debug, Clone)]
pub struct FoldedConv {
    w: Tensor,
    b: Tensor,
    stride: usize,
    padding: usize,
}

impl FoldedConv {
    fn fold(store: &ParamStore, scene: usize, cb: &ConvBn) -> Result<Self, Error> {
        let w = store.select(&cb.conv.slot, scene)?.remove(0);
        let (scale, shift) = cb.bn.folded(store, scene)?;
        let c = scale.dim(0)?;
        let w = w.broadcast_mul(&scale.reshape((c, 1, 1, 1))?)?.detach();
        Ok(FoldedConv {
            w,
            b: shift.reshape((1, c, 1, 1))?.detach(),
            stride: cb.conv.stride(),
            padding: cb.conv.padding(),
        })
    }

    fn plain(w: Tensor, b: Tensor) -> Result<Self, Error> {
        let c = b.dim(0)?;
        Ok(FoldedConv {
            w: w.detach(),
            b: b.reshape((1, c, 1, 1))?.detach(),
            stride: 1,
            padding: 0,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor, Error> {
        Ok(conv2d(x, &self.w, self.stride, self.padding)?.broadcast_add(&self.b)?)
    }
}

#[derive(Debug, Clone)]
struct FoldedSe {
    w1: Tensor,
    b1: Tensor,
    w2: Tensor,
    b2: Tensor,
}

impl FoldedSe {
    fn forward(&self, x: &Tensor) -> Result<Tensor, Error> {
        let (b, c, _, _) = x.dims4()?;
        let pooled = x.mean_keepdim((2, 3))?.reshape((b, c))?;
        let h = pooled.matmul(&self.w1)?.broadcast_add(&self.b1)?.relu()?;
        let g = candle_nn::ops::sigmoid(&h.matmul(&self.w2)?.broadcast_add(&self.b2)?)?;
        Ok(x.broadcast_mul(&g.reshape((b, c, 1, 1))?)?)
    }
}

#[derive(Debug, Clone)]
struct FoldedBlock {
    branch: Vec<FoldedConv>,
    downsample: Option<FoldedConv>,
    se: Option<FoldedSe>,
}

/// One scene's network ready for inference.
#[derive(Debug, Clone)]
pub struct InferenceNet {
    config: NetConfig,
    dtype: DType,
    stem: FoldedConv,
    blocks: Vec<FoldedBlock>,
    trunk: Vec<FoldedConv>,
    coord: [FoldedConv; 2],
    sigma: [FoldedConv; 2],
    centre: Tensor,
}

impl InferenceNet {
    /// Folds scene `scene` of `net`; `dtype` F32, or F16/BF16 for reduced-precision compute.
    pub fn new(net: &MultiSceneNet, scene: usize, dtype: DType) -> Result<Self, Error> {
        if scene >= net.scenes().len() {
            return Err(Error::InvalidInput(format!("the network has no scene {scene}")));
        }
        let store = &net.store;
        let fold = |cb: &ConvBn| FoldedConv::fold(store, scene, cb);
        let bb = net.backbone();
        let mut blocks = Vec::new();
        for b in &bb.blocks {
            let se = match &b.se {
                Some(se) => {
                    let get =
                        |t: &str| store.tensor(&Key::scene(scene, &format!("{}.{t}", se.name())));
                    Some(FoldedSe {
                        w1: get("fc1.w")?.t()?.contiguous()?.detach(),
                        b1: get("fc1.b")?.detach(),
                        w2: get("fc2.w")?.t()?.contiguous()?.detach(),
                        b2: get("fc2.b")?.detach(),
                    })
                }
                None => None,
            };
            blocks.push(FoldedBlock {
                branch: b.branch.iter().map(fold).collect::<Result<_, _>>()?,
                downsample: b.downsample.as_ref().map(fold).transpose()?,
                se,
            });
        }
        let head = net.head();
        let out = |o: &crate::net::head::OutConv| {
            let (w, b) = o.weights(store, scene)?;
            FoldedConv::plain(w, b)
        };
        let centre = store
            .tensor(&Key::scene(scene, crate::net::model::CENTRE))?
            .reshape((1, 3, 1, 1))?
            .detach();
        let folded = InferenceNet {
            config: net.config().clone(),
            dtype: DType::F32,
            stem: fold(&bb.stem)?,
            blocks,
            trunk: head.trunk.iter().map(fold).collect::<Result<_, _>>()?,
            coord: [fold(&head.coord_branch)?, out(&head.coord_out)?],
            sigma: [fold(&head.sigma_branch)?, out(&head.sigma_out)?],
            centre,
        };
        folded.into_dtype(dtype)
    }

    fn into_dtype(mut self, dtype: DType) -> Result<Self, Error> {
        if dtype == DType::F32 {
            return Ok(self);
        }
        let cast = |c: &mut FoldedConv| -> Result<(), Error> {
            c.w = c.w.to_dtype(dtype)?;
            c.b = c.b.to_dtype(dtype)?;
            Ok(())
        };
        cast(&mut self.stem)?;
        for b in &mut self.blocks {
            b.branch.iter_mut().try_for_each(cast)?;
            if let Some(d) = &mut b.downsample {
                cast(d)?;
            }
            if let Some(se) = &mut b.se {
                for t in [&mut se.w1, &mut se.b1, &mut se.w2, &mut se.b2] {
                    *t = t.to_dtype(dtype)?;
                }
            }
        }
        self.trunk.iter_mut().chain(&mut self.coord).chain(&mut self.sigma).try_for_each(cast)?;
        self.dtype = dtype;
        Ok(self)
    }

    pub fn config(&self) -> &NetConfig {
        &self.config
    }

    /// Scene coordinates (world, metres) and uncertainty for `x` [B, 3, H, W]; results in f32.
    pub fn forward(&self, x: &Tensor) -> Result<Prediction, Error> {
        let x = x.to_dtype(self.dtype)?;
        let mut y = self.stem.forward(&x)?.relu()?;
        for b in &self.blocks {
            let mut z = y.clone();
            for (i, c) in b.branch.iter().enumerate() {
                z = c.forward(&z)?;
                if i + 1 < b.branch.len() {
                    z = z.relu()?;
                }
            }
            if let Some(se) = &b.se {
                z = se.forward(&z)?;
            }
            let shortcut = match &b.downsample {
                Some(d) => d.forward(&y)?,
                None => y,
            };
            y = (z + shortcut)?.relu()?;
        }
        for c in &self.trunk {
            y = c.forward(&y)?.relu()?;
        }
        let c = self.coord[1].forward(&self.coord[0].forward(&y)?.relu()?)?;
        let s = self.sigma[1].forward(&self.sigma[0].forward(&y)?.relu()?)?;
        let coords = c.to_dtype(DType::F32)?.broadcast_add(&self.centre)?;
        let sigma = sigma_from_logit(&s.to_dtype(DType::F32)?)?;
        Ok(Prediction { coords, sigma })
    }
}
