//! Argument pieces that several commands share: clap groups (`#[command(flatten)]`) and list
//! parsing. A leaf: it knows no command.

/// `--seed`: the seed of the evaluation environments' reset noise (and of sampling with
/// `--stochastic`), the same for `eval` and `render` so a video shows the episodes `eval` scored.
#[derive(Debug, Clone, clap::Args)]
pub struct EpisodeSeed {
    /// Seed of the environments' reset noise (and of the sampling with --stochastic).
    #[arg(long = "seed", default_value_t = 12345)]
    pub seed: u64,
}

/// A list argument, "1 2 4 8" or "1,2,4,8", each item parsed; `what` names the flag in errors.
pub fn list<T: std::str::FromStr>(text: &str, what: &str) -> anyhow::Result<Vec<T>> {
    text.split(|c: char| c == ',' || c.is_whitespace())
        .filter(|w| !w.is_empty())
        .map(|w| {
            w.parse()
                .map_err(|_| anyhow::anyhow!("{what}: {w:?} is not valid"))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_list_argument_splits_on_commas_and_spaces_and_names_a_bad_item() {
        assert_eq!(
            super::list::<u32>("1, 2 4", "x").expect("list"),
            vec![1, 2, 4]
        );
        let e = super::list::<u32>("1 two", "--seeds").expect_err("two");
        assert_eq!(e.to_string(), "--seeds: \"two\" is not valid");
    }
}
