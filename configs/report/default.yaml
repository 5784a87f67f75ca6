title: null
formats: [html, md, json]
