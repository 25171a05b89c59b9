//! The README, the Docker files and the CLI must agree on binary, port and variables.
fn read(p: &str) -> String {
    std::fs::read_to_string(format!("{}/{p}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

#[test]
fn readme_docker_and_cli_agree() {
    let readme = read("README.md");
    let dockerfile = read("docker/Dockerfile");
    let compose = read("docker/compose.yaml");
    assert!(readme.contains("cargo run --release -- serve --data-dir data"));
    assert!(
        readme.contains("\ncargo test "),
        "README names the test command"
    );
    assert!(
        read(".ci/run").contains("cargo test"),
        ".ci/run runs the README's test command"
    );
    assert!(
        dockerfile.contains("ENTRYPOINT [\"tlscarbon\"]") && dockerfile.contains("CMD [\"serve\"]")
    );
    assert!(compose.contains("command: [\"serve\"]"));
    for port in ["EXPOSE 8080", "TLSCARBON_BIND=0.0.0.0:8080"] {
        assert!(dockerfile.contains(port), "Dockerfile lacks {port}");
    }
    assert!(
        compose.contains("\"8080:8080\"") && compose.contains("TLSCARBON_BIND: \"0.0.0.0:8080\"")
    );
    let help = std::process::Command::new(env!("CARGO_BIN_EXE_tlscarbon"))
        .args(["serve", "--help"])
        .output()
        .unwrap();
    let help = String::from_utf8(help.stdout).unwrap();
    for var in [
        "TLSCARBON_BIND",
        "TLSCARBON_DATA_DIR",
        "TLSCARBON_DATABASE_URL",
        "TLSCARBON_MAX_UPLOAD_MB",
        "TLSCARBON_WORKERS",
        "TLSCARBON_THREADS",
        "TLSCARBON_WOOD_DENSITY",
    ] {
        assert!(help.contains(var), "serve --help lacks {var}");
        assert!(readme.contains(var), "README lacks {var}");
    }
    for var in ["TLSCARBON_BIND", "TLSCARBON_DATA_DIR"] {
        assert!(
            dockerfile.contains(var) && compose.contains(var),
            "Docker files lack {var}"
        );
    }
    assert!(
        readme.contains("127.0.0.1:8080") && help.contains("127.0.0.1:8080"),
        "default bind documented in both"
    );
}

/// The distributed compose file runs commands and variables the binary has.
#[test]
fn the_distributed_compose_file_names_real_commands_and_variables() {
    let compose = read("docker/compose.distributed.yaml");
    let help = |cmd: &str| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_tlscarbon"))
            .args([cmd, "--help"])
            .output()
            .unwrap();
        assert!(out.status.success(), "tlscarbon {cmd} --help");
        String::from_utf8(out.stdout).unwrap()
    };
    let (serve, worker) = (help("serve"), help("worker"));
    assert!(
        compose.contains("command: [\"serve\", \"--no-workers\"]")
            && serve.contains("--no-workers")
    );
    assert!(compose.contains("command: [\"worker\"]"));
    let vars: Vec<&str> = compose
        .split(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
        .filter(|w| w.starts_with("TLSCARBON_"))
        .collect();
    assert!(vars.len() >= 4, "{vars:?}");
    for var in vars {
        assert!(
            serve.contains(var) && worker.contains(var),
            "{var} is no setting of serve and worker"
        );
        assert!(read("README.md").contains(var), "README lacks {var}");
    }
}

/// Every source path the README and docs/ARCHITECTURE.md name in backticks (`src/…`,
/// `crates/…`, `tests/…`, `migrations/…`) exists: the map must not point at moved files.
#[test]
fn the_paths_the_docs_name_exist() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    for doc in ["README.md", "docs/ARCHITECTURE.md"] {
        let text = read(doc);
        for piece in text.split('`').skip(1).step_by(2) {
            let path = piece.trim_end_matches([',', '.', ':']);
            let named = ["src/", "crates/", "tests/", "migrations/"]
                .iter()
                .any(|p| path.starts_with(p));
            if !named || path.contains(['*', ' ', '{', '<']) {
                continue;
            }
            assert!(
                root.join(path).exists(),
                "{doc} names {path}, which does not exist"
            );
        }
    }
}
