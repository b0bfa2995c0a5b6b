//! `se3et convert`: rewrite a point cloud in another format or encoding.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::Context as _;
use se3et_cloud::io::{self, Encoding, Format};

/// Output encodings selectable on the command line.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum EncodingArg {
    /// Text.
    Ascii,
    /// Little-endian binary.
    Binary,
    /// Big-endian binary (PLY, NPY).
    BinaryBigEndian,
    /// LZF-compressed binary (PCD).
    BinaryCompressed,
}

impl From<EncodingArg> for Encoding {
    fn from(arg: EncodingArg) -> Self {
        match arg {
            EncodingArg::Ascii => Encoding::Ascii,
            EncodingArg::Binary => Encoding::Binary,
            EncodingArg::BinaryBigEndian => Encoding::BinaryBigEndian,
            EncodingArg::BinaryCompressed => Encoding::BinaryCompressed,
        }
    }
}

/// Where and how to write a cloud: shared by `convert` and `downsample`.
#[derive(clap::Args)]
pub struct OutputArgs {
    /// Read the input as this format whatever its extension: ply, pcd, npy, xyz, bin.
    #[arg(long)]
    pub in_format: Option<Format>,
    /// Write this format whatever the output extension.
    #[arg(long)]
    pub out_format: Option<Format>,
    /// Output encoding (default: binary, ascii for xyz).
    #[arg(long, value_enum)]
    pub encoding: Option<EncodingArg>,
}

impl OutputArgs {
    /// The format and encoding for `output`.
    ///
    /// # Errors
    /// When no format is given and the extension names none.
    pub fn target(&self, output: &std::path::Path) -> anyhow::Result<(Format, Encoding)> {
        let format = match self.out_format {
            Some(format) => format,
            None => Format::from_path(output).context("pass --out-format")?,
        };
        let encoding = self
            .encoding
            .map_or(format.default_encoding(), Encoding::from);
        Ok((format, encoding))
    }
}

/// Arguments of `se3et convert`.
#[derive(clap::Args)]
pub struct Args {
    /// The input point cloud (any format `info` reads, 3DMatch `.pth` fragments included).
    pub input: PathBuf,
    /// The output file; its extension picks the format unless --out-format is given.
    pub output: PathBuf,
    /// Formats and encoding.
    #[command(flatten)]
    pub output_args: OutputArgs,
}

/// Reads the input of `convert` and `downsample`: `.pth` fragments (points only) as well as
/// every format of `se3et_cloud::io` (`in_format` overrides the extension).
///
/// # Errors
/// When the file cannot be read.
pub fn read_input(
    path: &std::path::Path,
    in_format: Option<Format>,
) -> anyhow::Result<se3et_cloud::PointCloud> {
    if in_format.is_none() && se3et::data::threedmatch::is_pth(path) {
        return se3et::read_cloud(path).context("cannot read the input");
    }
    Ok(io::read_file(path, in_format)
        .context("cannot read the input")?
        .cloud)
}

/// Attributes of the cloud that `format` cannot store.
pub fn dropped_attributes(cloud: &se3et_cloud::PointCloud, format: Format) -> Vec<&'static str> {
    let mut dropped = Vec::new();
    if matches!(format, Format::Npy | Format::KittiBin) {
        if cloud.normals.is_some() {
            dropped.push("normals");
        }
        if cloud.colors.is_some() {
            dropped.push("colors");
        }
    }
    dropped
}

/// Runs `se3et convert`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (format, encoding) = args.output_args.target(&args.output)?;
    let cloud = read_input(&args.input, args.output_args.in_format)?;
    let dropped = dropped_attributes(&cloud, format);
    if !dropped.is_empty() {
        tracing::warn!(
            "{format} cannot store {}; they are dropped",
            dropped.join(" and ")
        );
    }
    io::write_as(&args.output, &cloud, format, encoding).context("cannot write the output")?;
    writeln!(
        std::io::stdout().lock(),
        "wrote {} points to {} ({format}, {encoding})",
        cloud.len(),
        args.output.display()
    )?;
    Ok(())
}
