//! Activation points: a stable id and name for every activation tensor of
//! the data flow. Names are `prefix + suffix` where the prefix is the
//! producing module's parameter prefix (the checkpoint names), so an int8
//! blob can carry a point's per-tensor quantisation as `act.<name>.scale` /
//! `act.<name>.zero_point` and a calibration observer can key statistics by
//! name. Ids ([`Point::index`]) index per-point tables; appending a point at
//! the end keeps every existing id.

macro_rules! points {
    ($($(#[doc = $doc:literal])* $v:ident = $prefix:literal $suffix:literal,)*) => {
        /// An activation tensor of the network (see the module docs).
        #[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
        #[repr(u16)]
        pub enum Point {
            #[default]
            $($(#[doc = $doc])* $v,)*
        }

        impl Point {
            /// Every point, in id order.
            pub const ALL: [Point; Point::COUNT] = [$(Point::$v,)*];
            /// Number of points.
            pub const COUNT: usize = [$(Point::$v,)*].len();

            /// The producing module's parameter prefix and the output suffix.
            pub const fn name_parts(self) -> (&'static str, &'static str) {
                match self {
                    $(Point::$v => ($prefix, $suffix),)*
                }
            }
        }
    };
}

impl Point {
    /// Index in `0..COUNT`, stable across releases.
    pub const fn index(self) -> usize {
        self as usize
    }

    /// Writes the full name (`prefix` + `suffix`).
    pub fn write_name(self, f: &mut impl core::fmt::Write) -> core::fmt::Result {
        let (a, b) = self.name_parts();
        f.write_str(a)?;
        f.write_str(b)
    }
}

impl core::fmt::Display for Point {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let (a, b) = self.name_parts();
        write!(f, "{a}{b}")
    }
}

/// Points of one attention block (projections, core, output projection,
/// post-norm).
#[derive(Clone, Copy, Debug)]
pub(crate) struct AttnPoints {
    pub q: Point,
    pub k: Point,
    pub v: Point,
    pub attn: Point,
    pub out: Point,
    pub norm: Point,
}

/// Points of one post-norm FFN block.
#[derive(Clone, Copy, Debug)]
pub(crate) struct FfnPoints {
    pub hidden: Point,
    pub out: Point,
    pub norm: Point,
}

macro_rules! attn_points {
    ($q:ident, $k:ident, $v:ident, $a:ident, $o:ident, $n:ident) => {
        AttnPoints {
            q: Point::$q,
            k: Point::$k,
            v: Point::$v,
            attn: Point::$a,
            out: Point::$o,
            norm: Point::$n,
        }
    };
}
pub(crate) use attn_points;

points! {
    /// Network input, raster bytes / 255 `[2][128][128]`.
    Raster = "perception" ".raster",
    /// BEV encoder convolution 1 after ReLU (CHW; conv 4 = F_bev, also its tokens and the FGSIM regions).
    Enc1 = "perception.encoder.conv1" ".out",
    /// BEV encoder convolution 2 after ReLU (CHW; conv 4 = F_bev, also its tokens and the FGSIM regions).
    Enc2 = "perception.encoder.conv2" ".out",
    /// BEV encoder convolution 3 after ReLU (CHW; conv 4 = F_bev, also its tokens and the FGSIM regions).
    Enc3 = "perception.encoder.conv3" ".out",
    /// BEV encoder convolution 4 after ReLU (CHW; conv 4 = F_bev, also its tokens and the FGSIM regions).
    Enc4 = "perception.encoder.conv4" ".out",
    /// Semantic logits (f32), reported one 64-cell row at a time.
    SegLogits = "perception.seg" ".logits",
    /// F_bev tokens + positional embedding (cross-attention keys).
    BevKeys = "perception" ".bev_keys",
    /// Scaled ego-status features (f32).
    EgoFeatures = "perception.ego_encoder" ".in",
    /// Ego encoding.
    EgoToken = "perception.ego_encoder" ".out",
    /// Learned queries + ego encoding on the planning query.
    Queries = "perception" ".queries",
    /// Decoder layer 0 self-attention: query projection.
    L0SaQ = "perception.decoder.layer0.self_attn" ".q",
    /// Decoder layer 0 self-attention: key projection.
    L0SaK = "perception.decoder.layer0.self_attn" ".k",
    /// Decoder layer 0 self-attention: value projection.
    L0SaV = "perception.decoder.layer0.self_attn" ".v",
    /// Decoder layer 0 self-attention: attention core output.
    L0SaAttn = "perception.decoder.layer0.self_attn" ".attn",
    /// Decoder layer 0 self-attention: output projection.
    L0SaOut = "perception.decoder.layer0.self_attn" ".out",
    /// Decoder layer 0 self-attention: post-norm output (block output).
    L0SaNorm = "perception.decoder.layer0.self_attn" ".norm",
    /// Decoder layer 0 cross-attention: query projection.
    L0CaQ = "perception.decoder.layer0.cross_attn" ".q",
    /// Decoder layer 0 cross-attention: key projection.
    L0CaK = "perception.decoder.layer0.cross_attn" ".k",
    /// Decoder layer 0 cross-attention: value projection.
    L0CaV = "perception.decoder.layer0.cross_attn" ".v",
    /// Decoder layer 0 cross-attention: attention core output.
    L0CaAttn = "perception.decoder.layer0.cross_attn" ".attn",
    /// Decoder layer 0 cross-attention: output projection.
    L0CaOut = "perception.decoder.layer0.cross_attn" ".out",
    /// Decoder layer 0 cross-attention: post-norm output (block output).
    L0CaNorm = "perception.decoder.layer0.cross_attn" ".norm",
    /// Decoder layer 0 FFN: hidden layer (after ReLU).
    L0FfnHidden = "perception.decoder.layer0.ffn" ".hidden",
    /// Decoder layer 0 FFN: second layer.
    L0FfnOut = "perception.decoder.layer0.ffn" ".out",
    /// Decoder layer 0 FFN: post-norm output (block output).
    L0FfnNorm = "perception.decoder.layer0.ffn" ".norm",
    /// Decoder layer 1 self-attention: query projection.
    L1SaQ = "perception.decoder.layer1.self_attn" ".q",
    /// Decoder layer 1 self-attention: key projection.
    L1SaK = "perception.decoder.layer1.self_attn" ".k",
    /// Decoder layer 1 self-attention: value projection.
    L1SaV = "perception.decoder.layer1.self_attn" ".v",
    /// Decoder layer 1 self-attention: attention core output.
    L1SaAttn = "perception.decoder.layer1.self_attn" ".attn",
    /// Decoder layer 1 self-attention: output projection.
    L1SaOut = "perception.decoder.layer1.self_attn" ".out",
    /// Decoder layer 1 self-attention: post-norm output (block output).
    L1SaNorm = "perception.decoder.layer1.self_attn" ".norm",
    /// Decoder layer 1 cross-attention: query projection.
    L1CaQ = "perception.decoder.layer1.cross_attn" ".q",
    /// Decoder layer 1 cross-attention: key projection.
    L1CaK = "perception.decoder.layer1.cross_attn" ".k",
    /// Decoder layer 1 cross-attention: value projection.
    L1CaV = "perception.decoder.layer1.cross_attn" ".v",
    /// Decoder layer 1 cross-attention: attention core output.
    L1CaAttn = "perception.decoder.layer1.cross_attn" ".attn",
    /// Decoder layer 1 cross-attention: output projection.
    L1CaOut = "perception.decoder.layer1.cross_attn" ".out",
    /// Decoder layer 1 cross-attention: post-norm output (block output).
    L1CaNorm = "perception.decoder.layer1.cross_attn" ".norm",
    /// Decoder layer 1 FFN: hidden layer (after ReLU).
    L1FfnHidden = "perception.decoder.layer1.ffn" ".hidden",
    /// Decoder layer 1 FFN: second layer.
    L1FfnOut = "perception.decoder.layer1.ffn" ".out",
    /// Decoder layer 1 FFN: post-norm output (block output).
    L1FfnNorm = "perception.decoder.layer1.ffn" ".norm",
    /// Detection head hidden layer.
    DetHidden = "perception.det_head" ".hidden",
    /// Detection head output (f32, before tanh).
    DetOut = "perception.det_head" ".out",
    /// Sinusoidal encoding of the normalised anchors (f32).
    AnchorPosenc = "proposal.anchor_encoder" ".in",
    /// Anchor encoder hidden layer.
    AnchorHidden = "proposal.anchor_encoder" ".hidden",
    /// Anchor encoding.
    AnchorEnc = "proposal.anchor_encoder" ".out",
    /// Anchor encoding + planning token.
    PropQuery = "proposal" ".query",
    /// [planning token; agent tokens].
    PropKeys = "proposal" ".keys",
    /// Proposal cross-attention: query projection.
    PropCaQ = "proposal.cross_attn" ".q",
    /// Proposal cross-attention: key projection.
    PropCaK = "proposal.cross_attn" ".k",
    /// Proposal cross-attention: value projection.
    PropCaV = "proposal.cross_attn" ".v",
    /// Proposal cross-attention: attention core output.
    PropCaAttn = "proposal.cross_attn" ".attn",
    /// Proposal cross-attention: output projection.
    PropCaOut = "proposal.cross_attn" ".out",
    /// Proposal cross-attention: post-norm output (block output).
    PropCaNorm = "proposal.cross_attn" ".norm",
    /// Proposal FFN: hidden layer (after ReLU).
    PropFfnHidden = "proposal.ffn" ".hidden",
    /// Proposal FFN: second layer.
    PropFfnOut = "proposal.ffn" ".out",
    /// Proposal FFN: post-norm output (block output).
    PropFfnNorm = "proposal.ffn" ".norm",
    /// Proposal offset head hidden layer.
    PropRegHidden = "proposal.reg_head" ".hidden",
    /// Proposal offsets (f32).
    PropRegOut = "proposal.reg_head" ".out",
    /// Proposal score logits (f32).
    PropScore = "proposal.score_head" ".out",
    /// Sinusoidal encoding of the normalised trajectory points (f32).
    TrajPosenc = "refiner.traj_encoder" ".in",
    /// Trajectory encoder hidden layer.
    TrajHidden = "refiner.traj_encoder" ".hidden",
    /// Trajectory encoding.
    TrajEnc = "refiner.traj_encoder" ".out",
    /// Sinusoidal timestep embedding (f32).
    TimeEmb = "refiner.time_mlp" ".in",
    /// Time MLP hidden layer (after Mish).
    TimeHidden = "refiner.time_mlp" ".hidden",
    /// Time embedding.
    TimeOut = "refiner.time_mlp" ".out",
    /// Trajectory encoding + time embedding.
    RefQuery = "refiner" ".query",
    /// BEV-modulation point weights (f32, after softmax).
    BevModWeights = "refiner.bev_mod" ".weights",
    /// Softmax-weighted F_bev samples at the waypoints.
    BevModSample = "refiner.bev_mod" ".sample",
    /// BEV-modulation output projection.
    BevModOut = "refiner.bev_mod" ".out",
    /// BEV-modulation post-norm output.
    BevModNorm = "refiner.bev_mod" ".norm",
    /// FGSIM (drivable area): selected tokens + their positional embedding.
    FdRegionKeys = "refiner.fgsim_drivable" ".region_keys",
    /// FGSIM (drivable area): global query projection.
    FdGQ = "refiner.fgsim_drivable" ".global.q",
    /// FGSIM (drivable area): global key projection.
    FdGK = "refiner.fgsim_drivable" ".global.k",
    /// FGSIM (drivable area): global value projection.
    FdGV = "refiner.fgsim_drivable" ".global.v",
    /// FGSIM (drivable area): global attention core.
    FdGAttn = "refiner.fgsim_drivable" ".global.attn",
    /// FGSIM (drivable area): global attention output Q_c.
    FdGOut = "refiner.fgsim_drivable" ".global.out",
    /// FGSIM (drivable area): deformable sampling offsets in metres (f32).
    FdOffsets = "refiner.fgsim_drivable" ".deform.offsets",
    /// FGSIM (drivable area): deformable point weights (f32, after softmax).
    FdWeights = "refiner.fgsim_drivable" ".deform.weights",
    /// FGSIM (drivable area): weighted deformable samples.
    FdSample = "refiner.fgsim_drivable" ".deform.sample",
    /// FGSIM (drivable area): local deformable output Q_d.
    FdDeform = "refiner.fgsim_drivable" ".deform.out",
    /// FGSIM (drivable area): [Q_c; Q_d].
    FdConcat = "refiner.fgsim_drivable" ".concat",
    /// FGSIM (drivable area): gate g (f32, after sigmoid).
    FdGate = "refiner.fgsim_drivable" ".gate",
    /// FGSIM (drivable area): Q_c·g + Q_d·(1 − g).
    FdFused = "refiner.fgsim_drivable" ".fused",
    /// FGSIM (drivable area): post-norm output.
    FdNorm = "refiner.fgsim_drivable" ".norm",
    /// FGSIM (traffic participants): selected tokens + their positional embedding.
    FaRegionKeys = "refiner.fgsim_agents" ".region_keys",
    /// FGSIM (traffic participants): global query projection.
    FaGQ = "refiner.fgsim_agents" ".global.q",
    /// FGSIM (traffic participants): global key projection.
    FaGK = "refiner.fgsim_agents" ".global.k",
    /// FGSIM (traffic participants): global value projection.
    FaGV = "refiner.fgsim_agents" ".global.v",
    /// FGSIM (traffic participants): global attention core.
    FaGAttn = "refiner.fgsim_agents" ".global.attn",
    /// FGSIM (traffic participants): global attention output Q_c.
    FaGOut = "refiner.fgsim_agents" ".global.out",
    /// FGSIM (traffic participants): deformable sampling offsets in metres (f32).
    FaOffsets = "refiner.fgsim_agents" ".deform.offsets",
    /// FGSIM (traffic participants): deformable point weights (f32, after softmax).
    FaWeights = "refiner.fgsim_agents" ".deform.weights",
    /// FGSIM (traffic participants): weighted deformable samples.
    FaSample = "refiner.fgsim_agents" ".deform.sample",
    /// FGSIM (traffic participants): local deformable output Q_d.
    FaDeform = "refiner.fgsim_agents" ".deform.out",
    /// FGSIM (traffic participants): [Q_c; Q_d].
    FaConcat = "refiner.fgsim_agents" ".concat",
    /// FGSIM (traffic participants): gate g (f32, after sigmoid).
    FaGate = "refiner.fgsim_agents" ".gate",
    /// FGSIM (traffic participants): Q_c·g + Q_d·(1 − g).
    FaFused = "refiner.fgsim_agents" ".fused",
    /// FGSIM (traffic participants): post-norm output.
    FaNorm = "refiner.fgsim_agents" ".norm",
    /// Refiner cross-attention to the agent tokens: query projection.
    AgentAttnQ = "refiner.agent_attn" ".q",
    /// Refiner cross-attention to the agent tokens: key projection.
    AgentAttnK = "refiner.agent_attn" ".k",
    /// Refiner cross-attention to the agent tokens: value projection.
    AgentAttnV = "refiner.agent_attn" ".v",
    /// Refiner cross-attention to the agent tokens: attention core output.
    AgentAttnAttn = "refiner.agent_attn" ".attn",
    /// Refiner cross-attention to the agent tokens: output projection.
    AgentAttnOut = "refiner.agent_attn" ".out",
    /// Refiner cross-attention to the agent tokens: post-norm output (block output).
    AgentAttnNorm = "refiner.agent_attn" ".norm",
    /// Refiner cross-attention to the planning token: query projection.
    EgoAttnQ = "refiner.ego_attn" ".q",
    /// Refiner cross-attention to the planning token: key projection.
    EgoAttnK = "refiner.ego_attn" ".k",
    /// Refiner cross-attention to the planning token: value projection.
    EgoAttnV = "refiner.ego_attn" ".v",
    /// Refiner cross-attention to the planning token: attention core output.
    EgoAttnAttn = "refiner.ego_attn" ".attn",
    /// Refiner cross-attention to the planning token: output projection.
    EgoAttnOut = "refiner.ego_attn" ".out",
    /// Refiner cross-attention to the planning token: post-norm output (block output).
    EgoAttnNorm = "refiner.ego_attn" ".norm",
    /// Refiner FFN: hidden layer (after ReLU).
    RefFfnHidden = "refiner.ffn" ".hidden",
    /// Refiner FFN: second layer.
    RefFfnOut = "refiner.ffn" ".out",
    /// Refiner FFN: post-norm output (block output).
    RefFfnNorm = "refiner.ffn" ".norm",
    /// Mish of the time embedding (f32).
    TimeModIn = "refiner.time_mod" ".in",
    /// Time modulation scale and shift (f32).
    TimeMod = "refiner.time_mod" ".out",
    /// Time-modulated queries.
    Modulated = "refiner" ".modulated",
    /// Refiner trajectory head hidden layer.
    RefRegHidden = "refiner.reg_head" ".hidden",
    /// Refiner trajectory head output (f32).
    RefRegOut = "refiner.reg_head" ".out",
    /// Refiner confidence head hidden layer.
    ScoreHidden = "refiner.score_head" ".hidden",
    /// Refiner confidence correction (f32).
    ScoreOut = "refiner.score_head" ".out",
    /// FGSIM (drivable area): masked region features F_R = M ⊙ F_bev.
    FdMasked = "refiner.fgsim_drivable" ".masked",
    /// FGSIM (traffic participants): masked region features F_R = M ⊙ F_bev.
    FaMasked = "refiner.fgsim_agents" ".masked",
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use core::fmt::Write;

    /// A name in fixed storage (twice the format's name limit: a longer
    /// name fails the write, so the test).
    #[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
    struct Name([u8; 2 * crate::format::MAX_NAME_LEN], usize);

    impl Name {
        const EMPTY: Name = Name([0; 2 * crate::format::MAX_NAME_LEN], 0);
        fn as_str(&self) -> &str {
            core::str::from_utf8(&self.0[..self.1]).unwrap()
        }
    }

    impl Write for Name {
        fn write_str(&mut self, s: &str) -> core::fmt::Result {
            let end = self.1 + s.len();
            self.0
                .get_mut(self.1..end)
                .ok_or(core::fmt::Error)?
                .copy_from_slice(s.as_bytes());
            self.1 = end;
            Ok(())
        }
    }

    fn display(p: Point) -> Name {
        let mut n = Name::EMPTY;
        write!(n, "{p}").unwrap();
        n
    }

    #[test]
    fn ids_are_dense_and_names_unique_and_fit_the_format() {
        assert_eq!(Point::ALL.len(), Point::COUNT);
        let mut names = [Name::EMPTY; Point::COUNT];
        for ((i, p), slot) in Point::ALL.iter().enumerate().zip(names.iter_mut()) {
            assert_eq!(p.index(), i);
            let n = display(*p);
            let mut w = Name::EMPTY;
            p.write_name(&mut w).unwrap();
            assert_eq!(n.as_str(), w.as_str());
            let n = n.as_str();
            // An int8 blob stores `act.<name>.zero_point`: must fit 64 bytes.
            assert!(
                "act.".len() + n.len() + ".zero_point".len() <= crate::format::MAX_NAME_LEN,
                "{n}"
            );
            *slot = display(*p);
        }
        names.sort_unstable();
        assert!(
            names.windows(2).all(|w| w[0].as_str() != w[1].as_str()),
            "duplicate names"
        );
        assert_eq!(display(Point::Raster).as_str(), "perception.raster");
        assert_eq!(
            display(Point::L1CaK).as_str(),
            "perception.decoder.layer1.cross_attn.k"
        );
    }
}
