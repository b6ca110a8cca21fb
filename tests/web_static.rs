//! The embedded page is served by `server::web::router()` on a real port: the page, each of its
//! modules with a JavaScript media type, and a clear 404 for anything else.

use swarmloc::server::web;

async fn serve() -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, web::router()).await.unwrap() });
    format!("http://{addr}")
}

#[tokio::test]
async fn page_and_modules_are_served_from_the_binary() {
    let base = serve().await;
    let client = reqwest::Client::new();
    let res = client.get(format!("{base}/")).send().await.unwrap();
    assert_eq!(res.status(), 200);
    assert!(res.headers()["content-type"].to_str().unwrap().starts_with("text/html"));
    let html = res.text().await.unwrap();
    assert!(html.contains("<canvas id=\"map\""), "the page has the map canvas");
    assert!(html.contains("type=\"module\" src=\"static/app.js\""), "the page loads app.js as a module");

    for asset in web::ASSETS.iter().filter(|a| a.name.ends_with(".js")) {
        let res = client.get(format!("{base}/static/{}", asset.name)).send().await.unwrap();
        assert_eq!(res.status(), 200, "{}", asset.name);
        assert_eq!(res.headers()["content-type"], "text/javascript; charset=utf-8", "{}", asset.name);
        assert_eq!(res.text().await.unwrap(), asset.body, "{}", asset.name);
    }
    let css = client.get(format!("{base}/static/style.css")).send().await.unwrap();
    assert!(css.headers()["content-type"].to_str().unwrap().starts_with("text/css"));

    let missing = client.get(format!("{base}/static/nope.js")).send().await.unwrap();
    assert_eq!(missing.status(), 404);
    assert!(missing.text().await.unwrap().contains("static/nope.js"));
}

#[test]
fn the_ellipse_uses_the_two_dof_95_percent_quantile() {
    // The page's constant must be χ²₂(0.95) = −2 ln 0.05.
    let map = web::asset("map.js").unwrap().body;
    assert!(map.contains("CHI2_2DOF_95 = 5.991"));
    assert!((-2.0 * 0.05f64.ln() - 5.991).abs() < 5e-4);
}
